//! `laco process`: one process of a route, as `laco run` starts it. The orchestrator
//! (`laco run`) spawns a simulator and one agent per connected vehicle from this same
//! binary (and a bridge per host when the run is split across hosts); started by hand (with the run id and the session the orchestrator wrote) they
//! join that run.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;

#[derive(clap::Subcommand, Debug)]
pub enum ProcessCommand {
    /// The simulator: steps the world in lock-step with the agents (`laco_runtime::simulator`).
    Simulator(RunRef),
    /// One connected vehicle's agent (`laco_runtime::agent`).
    Agent {
        /// Which connected vehicle (0-based).
        #[arg(long)]
        vehicle: u32,
        #[command(flatten)]
        run: RunRef,
    },
    /// The bridge of one host of a run split across hosts (`laco run --hosts`,
    /// `laco_runtime::bridge`); `--run-id` is that host's iceoryx2 domain.
    Bridge {
        /// Which host (0: the orchestrator's, the hub the others link to).
        #[arg(long)]
        host: u32,
        #[command(flatten)]
        run: RunRef,
    },
}

/// The run a process joins.
#[derive(clap::Args, Debug)]
pub struct RunRef {
    /// The run's id (its iceoryx2 prefix).
    #[arg(long)]
    pub run_id: String,
    /// The session file the orchestrator wrote for the route.
    #[arg(long)]
    pub session: PathBuf,
}

pub fn run(cmd: ProcessCommand) -> Result<ExitCode> {
    match cmd {
        ProcessCommand::Simulator(r) => laco_runtime::simulator::serve(&r.session, &r.run_id)?,
        ProcessCommand::Agent { vehicle, run } => {
            let counts = laco_runtime::agent::run_agent(&run.session, &run.run_id, vehicle)?;
            tracing::info!(vehicle, ?counts, "route ended");
        }
        ProcessCommand::Bridge { host, run } => laco_runtime::bridge::serve(&run.session, &run.run_id, host)?,
    }
    Ok(ExitCode::SUCCESS)
}
