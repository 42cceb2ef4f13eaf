//! `laco host`: this machine as one host of a run split across machines. `laco run
//! --hosts FILE` on host 0 runs the orchestrator and the simulator; on each other machine
//! `laco host --hub ENDPOINT --host K` joins every route: it receives the route's session
//! from host 0's bridge, runs the agents of the vehicles placed on host K in an iceoryx2
//! domain of its own, and bridges them to host 0 over Zenoh (`laco_runtime::bridge::join`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};

/// Arguments of `laco host`.
#[derive(clap::Args, Debug)]
pub struct HostArgs {
    /// Host 0's bridge as this machine reaches it: `tcp/HOST:PORT`, the port of the hosts
    /// file's `hub` (e.g. tcp/192.168.1.10:7447).
    #[arg(long, value_name = "ENDPOINT")]
    pub hub: String,
    /// This host's index in the hosts file (1, 2, …): vehicle v runs on host v mod N.
    #[arg(long)]
    pub host: u32,
    /// Serve this many routes, then exit (default: until Ctrl-C).
    #[arg(long, value_name = "N")]
    pub routes: Option<usize>,
    /// Seconds to wait for each route's hub before giving up.
    #[arg(long, default_value_t = 600.0, value_name = "S")]
    pub wait_s: f64,
    /// Where each route's session copy and agent logs go while it runs (default: $TMPDIR/laco-host).
    #[arg(long, value_name = "DIR")]
    pub work_dir: Option<PathBuf>,
}

pub fn run(args: HostArgs) -> Result<ExitCode> {
    if !(args.wait_s.is_finite() && args.wait_s > 0.0) {
        bail!("--wait-s must be positive");
    }
    if !laco_bus::net::is_tcp_endpoint(&args.hub) {
        bail!("--hub {:?}: a Zenoh TCP endpoint, tcp/HOST:PORT", args.hub);
    }
    let o = laco_runtime::bridge::JoinOptions {
        hub: args.hub,
        host: args.host,
        work_dir: args.work_dir.unwrap_or_else(|| std::env::temp_dir().join("laco-host")),
        routes: args.routes,
        wait: Duration::from_secs_f64(args.wait_s),
        program: std::env::current_exe().context("finding the laco binary to spawn")?,
    };
    let served = laco_runtime::bridge::join(&o)?;
    eprintln!("host {}: served {served} route(s)", o.host);
    Ok(ExitCode::SUCCESS)
}
