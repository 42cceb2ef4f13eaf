//! `laco run`: the orchestrator of a multi-process run (its children: `laco process`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use laco_proto::CommMode;
use laco_runtime::orchestrator::channel::Latency;
use laco_runtime::orchestrator::profile::{ChannelOverrides, Faults, assemble, load_channel, load_faults, load_hosts};
use laco_runtime::orchestrator::{HostKind, Hosts};
use laco_runtime::orchestrator::{RunOptions, RunReport, run_route};
use laco_sim::episode::EpisodeConfig;
use laco_sim::expert::DriverKind;
use laco_sim::scoring::{ScoringPreset, ScoringProtocol};
use laco_sim::sensors::RigSpec;
use laco_sim::suite::Suite;

use crate::inputs::load_map;
use crate::output::{Progress, emit};

/// Arguments of `laco run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// A scenario: a suite .toml file, or the name of a route of the full suite (e.g. r03).
    #[arg(long, value_name = "FILE|NAME", conflicts_with = "suite")]
    pub scenario: Option<String>,
    /// A route suite: full, quick, smoke, a suite file, or generated:N:SEED (N routes of the
    /// training routes' generator; default: the smoke suite's route).
    #[arg(long)]
    pub suite: Option<String>,
    /// Connected vehicles per route.
    #[arg(long, default_value_t = 2)]
    pub vehicles: usize,
    /// Communication mode: noncollab (ego only), perception (late fusion of detections,
    /// rule-based expert or, with --driver model, the model's object tokens), language (reasoning text), visual (projected observation
    /// tokens), naive-kv (full KV cache, every layer), laco (ILD + CHSA + SSKD).
    #[arg(long, default_value = "perception")]
    pub comm: CommMode,
    #[command(flatten)]
    pub laco: LacoArgs,
    /// Who drives each vehicle: model (the driving model) or sensor (the rule-based expert
    /// on its own sensor). Default: sensor for --comm perception (late fusion feeds the
    /// expert's object list; with --driver model it feeds the model's object tokens), model
    /// otherwise.
    #[arg(long)]
    pub driver: Option<DriverKind>,
    /// The driving model's folder (default: the model built into the binary).
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Channel profile: default, urban, or a profile file.
    #[arg(long, default_value = "default", value_name = "NAME|FILE")]
    pub channel: String,
    /// Communication range, metres (overrides the profile).
    #[arg(long, value_name = "M")]
    pub range_m: Option<f64>,
    /// Latency: none, 100ms, fixed:100, uniform:50-150, normal:100,20, measured.
    #[arg(long, value_name = "SPEC")]
    pub latency: Option<Latency>,
    /// Independent loss probability (overrides the profile's loss model).
    #[arg(long, value_name = "P")]
    pub drop: Option<f64>,
    /// Per-sender bandwidth, Mbit/s: payload size becomes delay.
    #[arg(long, value_name = "B")]
    pub bandwidth_mbps: Option<f64>,
    /// Fault file: process faults (kill, hang), outages, corruption.
    #[arg(long, value_name = "FILE")]
    pub faults: Option<PathBuf>,
    /// Seconds without a control before a vehicle's route ends (communication timeout).
    #[arg(long, default_value_t = 60.0)]
    pub comm_timeout_s: f64,
    /// Largest V2V payload, bytes.
    #[arg(long, default_value_t = 1 << 20)]
    pub max_payload_bytes: usize,
    /// Only these routes (comma-separated names).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub route: Vec<String>,
    #[arg(long, value_name = "FILE")]
    pub map: Option<PathBuf>,
    #[arg(long, default_value = "paper")]
    pub preset: ScoringPreset,
    /// Write run.json, config.json and V*/results.json (leaderboard layout) into DIR.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Print the run's results as one JSON document.
    #[arg(long)]
    pub json: bool,
    /// Record every route as one MCAP file, DIR/<route>.mcap, which Foxglove opens and
    /// `laco render` draws: the scene, every vehicle's pose, state, decision and receive
    /// counters per tick, the V2V events, the score and the session.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// Also keep the JSON lines each MCAP file is made from (DIR/<route>/: session.json,
    /// ticks.jsonl, v2v.jsonl), for scripts; without it the folder goes once the route's
    /// MCAP file is written (a route that fails before that keeps it).
    #[arg(long, requires = "record")]
    pub record_jsonl: bool,
    /// Serve the run live on a Foxglove WebSocket at ADDR (default 127.0.0.1:8765; port 0
    /// picks a free one, printed on stderr): the channels of --record's MCAP file, route
    /// after route, a tick or two behind the simulator. In Foxglove: Open connection →
    /// Foxglove WebSocket → ws://ADDR.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = laco_runtime::orchestrator::live::DEFAULT_ADDR)]
    pub live: Option<String>,
    /// Split the run across hosts: each host an iceoryx2 domain of its own with a bridge
    /// process, vehicle v's agent on host v mod N, joined to host 0 (this machine: the
    /// orchestrator, the simulator and the channel model) by Zenoh. `local,local`: domains
    /// on this machine, bridged over loopback. A hosts file (config/hosts/) names where host
    /// 0's bridge listens and which hosts are other machines (`remote`), each of which runs
    /// `laco host --hub ENDPOINT --host K`. The results are those of the run on one host.
    #[arg(long, value_delimiter = ',', value_name = "local,local|FILE")]
    pub hosts: Vec<String>,
    /// Leave wall-clock measurements out (payload generation times, wall time, process ids):
    /// the same seed then prints byte-identical results. Not with a measured latency.
    #[arg(long)]
    pub deterministic: bool,
}

/// LACO's options and the paper's ablation switches (`--comm laco`; `naive-kv` uses
/// `--latent-steps` and `--kv-dtype`).
#[derive(clap::Args, Debug, Clone)]
pub struct LacoArgs {
    /// ILD latent steps m.
    #[arg(long, value_name = "M", default_value_t = 10)]
    pub latent_steps: usize,
    /// CHSA retention ratio ρ in (0, 1]: the share of prefill tokens sent.
    #[arg(long, value_name = "R", default_value_t = 0.3)]
    pub chsa_ratio: f64,
    /// SSKD depth L_comm: a share of the layers (0.1 or 10%) or a layer count (2).
    #[arg(long, value_name = "FRACTION|LAYERS", default_value = "10%")]
    pub sskd_depth: laco_proto::Depth,
    /// No latent steps (CHSA then scores the decision query's attention).
    #[arg(long)]
    pub no_ild: bool,
    /// Send every prefill token.
    #[arg(long)]
    pub no_chsa: bool,
    /// Send every layer (and fuse at every layer).
    #[arg(long)]
    pub no_sskd: bool,
    /// Element type of KV and visual payloads: f32 or f16.
    #[arg(long, value_name = "DTYPE", default_value = "f32")]
    pub kv_dtype: laco_proto::WireDType,
}

impl LacoArgs {
    pub fn options(&self) -> Result<laco_proto::CommOptions> {
        let o = laco_proto::CommOptions {
            latent_steps: self.latent_steps,
            chsa_ratio: self.chsa_ratio,
            sskd_depth: self.sskd_depth,
            ild: !self.no_ild,
            chsa: !self.no_chsa,
            sskd: !self.no_sskd,
            kv_dtype: self.kv_dtype,
            ..laco_proto::CommOptions::default()
        };
        o.check()?;
        Ok(o)
    }
}

pub(crate) fn options(args: &RunArgs) -> Result<(RunOptions, Suite)> {
    if args.vehicles == 0 || args.vehicles > laco_proto::wire::MAX_VEHICLES {
        bail!("--vehicles must be 1 to {}, got {}", laco_proto::wire::MAX_VEHICLES, args.vehicles);
    }
    let comm_options = args.laco.options()?;
    let driver = match (args.driver, args.comm) {
        (None, CommMode::Perception) => DriverKind::Sensor,
        (None, _) => DriverKind::Model,
        (Some(DriverKind::Privileged), _) => bail!("--driver privileged: agents see only their own sensor (use sensor or model)"),
        (Some(DriverKind::Sensor), m) if m.uses_model() => {
            bail!("--driver sensor with --comm {m}: this mode exchanges the driving model's payloads; use --driver model")
        }
        (Some(d), _) => d,
    };
    // Fail here, not in every agent, if the model cannot be used.
    let model_fingerprint = if driver == DriverKind::Model { Some(crate::inputs::load_vla(args.model.as_deref())?.fingerprint()?) } else { None };
    if !(args.comm_timeout_s.is_finite() && args.comm_timeout_s > 0.0) {
        bail!("--comm-timeout-s must be positive");
    }
    let map = load_map(args.map.as_ref())?;
    let mut suite = match (&args.scenario, &args.suite) {
        (Some(s), _) if s.ends_with(".toml") || std::path::Path::new(s).exists() => Suite::load(s, &map)?,
        (Some(name), _) => {
            let mut full = Suite::load("full", &map)?;
            full.routes.retain(|r| &r.name == name);
            if full.routes.is_empty() {
                bail!("--scenario: `{name}` is neither a file nor a route of the full suite");
            }
            full
        }
        (None, Some(s)) => crate::inputs::load_suite(s, &map)?,
        (None, None) => Suite::load("smoke", &map)?,
    };
    if !args.route.is_empty() {
        for name in &args.route {
            if !suite.routes.iter().any(|r| &r.name == name) {
                bail!("--route: suite `{}` has no route `{name}`", suite.name);
            }
        }
        suite.routes.retain(|r| args.route.contains(&r.name));
    }
    for r in &suite.routes {
        Suite::plan_vehicles(&map, r, args.vehicles).map_err(|e| anyhow::anyhow!("route `{}`: {e}", r.name))?;
    }
    let profile = load_channel(&args.channel)?;
    let hosts = match args.hosts.as_slice() {
        [file] if file.ends_with(".toml") || std::path::Path::new(file).is_file() => load_hosts(std::path::Path::new(file))?,
        list => {
            for (k, h) in list.iter().enumerate() {
                match h.as_str() {
                    "local" => {}
                    "remote" => bail!("--hosts: host {k} is remote; other machines need to know where host 0's bridge listens: give --hosts a hosts file (config/hosts/two-machines.toml)"),
                    _ => bail!("--hosts: host {k} is `{h}`: a host is `local` (an iceoryx2 domain on this machine), or give a hosts file"),
                }
            }
            Hosts { hosts: list.iter().map(|_| HostKind::Local).collect(), hub: None }
        }
    };
    let host_count = hosts.count();
    if host_count > args.vehicles {
        bail!("--hosts: {host_count} hosts for {} vehicles; every host needs a vehicle (vehicle v runs on host v mod {host_count})", args.vehicles);
    }
    let faults = match &args.faults {
        Some(p) => load_faults(p, args.vehicles, host_count)?,
        None => Faults::default(),
    };
    for (k, f) in faults.processes.iter().enumerate() {
        let host = f.host.map_or_else(|| hosts.of_vehicle(f.vehicle.unwrap_or(0) as usize), |h| h as usize);
        if hosts.kind(host) == HostKind::Remote {
            bail!("--faults: process[{k}] hits a process of host {host}, another machine; faults reach this machine's processes only");
        }
    }
    let overrides = ChannelOverrides { range_m: args.range_m, latency: args.latency, drop: args.drop, bandwidth_mbps: args.bandwidth_mbps };
    let channel = assemble(profile, &faults, &overrides).map_err(anyhow::Error::msg)?;
    if args.deterministic && !channel.is_deterministic() {
        bail!("--deterministic: a measured latency depends on the wall clock; choose another latency model");
    }
    let work_dir = match &args.out {
        Some(d) => d.join("processes"),
        None => std::env::temp_dir().join("laco-runs"),
    };
    let opts = RunOptions {
        episode: EpisodeConfig {
            driver,
            rig: RigSpec::front(),
            vehicles: args.vehicles,
            seed: args.seed,
            protocol: ScoringProtocol::preset(args.preset),
            ..EpisodeConfig::default()
        },
        comm: args.comm,
        comm_options: args.comm.uses_model().then_some(comm_options),
        channel,
        faults,
        map: args.map.clone(),
        model: args.model.clone(),
        model_fingerprint,
        comm_timeout_s: args.comm_timeout_s,
        max_payload_bytes: args.max_payload_bytes.max(1024),
        work_dir,
        keep_work_dir: args.out.is_some(),
        deterministic: args.deterministic,
        record: args.record.clone(),
        record_jsonl: args.record_jsonl,
        live: match &args.live {
            Some(addr) => {
                let server = laco_runtime::orchestrator::live::LiveServer::start(addr)?;
                eprintln!("live: Foxglove WebSocket on ws://{} (Foxglove: Open connection → Foxglove WebSocket)", server.addr());
                Some(std::sync::Arc::new(server))
            }
            None => None,
        },
        program: std::env::current_exe().context("finding the laco binary to spawn")?,
        hosts,
    };
    Ok((opts, suite))
}

pub fn run(args: RunArgs) -> Result<ExitCode> {
    let (opts, suite) = options(&args)?;
    let progress = Progress::new(suite.routes.len() as u64, "routes");
    let mut routes = Vec::new();
    for (k, r) in suite.routes.iter().enumerate() {
        routes.push(run_route(&opts, r).with_context(|| format!("route `{}`", r.name))?);
        progress.set(k as u64 + 1, suite.routes.len() as u64);
    }
    progress.finish();
    let run_id = routes.first().map(|r| r.run_id.clone()).unwrap_or_default();
    let report = RunReport::new(run_id, &opts, routes);
    if let Some(dir) = &args.out {
        laco_runtime::orchestrator::results::write_out(dir, &report, &opts)?;
    }
    let text = if args.json { serde_json::to_string_pretty(&report)? + "\n" } else { table(&report) };
    emit(&text)
}

fn table(r: &RunReport) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let _ = writeln!(o, "run {}  comm {}  seed {}  deterministic {}", r.run_id, r.comm, r.seed, r.deterministic);
    let _ = writeln!(
        o,
        "{:<8} {:>3} {:>7} {:>7} {:>6}  {:<14} {:>5} {:>5} {:>5} {:>5} {:>5} {:>8} {:>8}",
        "route", "V", "DS", "RC", "IS", "termination", "sent", "deliv", "lost", "range", "bad", "lat ms", "bytes"
    );
    for route in &r.routes {
        for v in &route.vehicles {
            let c = &v.comm;
            let _ = writeln!(
                o,
                "{:<8} {:>3} {:>7.2} {:>7.2} {:>6.3}  {:<14} {:>5} {:>5} {:>5} {:>5} {:>5} {:>8.2} {:>8.0}",
                route.route,
                format!("V{}", v.result.id),
                v.result.ds,
                v.result.rc,
                v.result.is,
                v.result.termination.key(),
                c.sent,
                c.delivered,
                c.lost,
                c.out_of_range,
                c.rejected_corrupt,
                c.mean_latency_ms,
                c.mean_payload_bytes
            );
        }
    }
    let _ = writeln!(o, "mean: DS {:.2}  RC {:.2}  IS {:.3}", r.mean.ds, r.mean.rc, r.mean.is);
    for v in &r.per_vehicle {
        let s = &v.score;
        let _ = write!(o, "  V{}: DS {:.2}  RC {:.2}  IS {:.3}", s.id, s.ds, s.rc, s.is);
        if v.sent > 0 || v.delivered > 0 {
            let _ = write!(o, "  sent {} × {:.1} KB  received {}, latency {:.2} ms (p95 {:.2})", v.sent, v.mean_payload_bytes / 1e3, v.delivered, v.mean_latency_ms, v.p95_latency_ms);
        }
        let _ = writeln!(o);
    }
    o
}
