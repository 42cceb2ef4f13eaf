//! `laco bench ...`: benchmarks that print the numbers README quotes.

use std::process::ExitCode;

use anyhow::{Context, Result, bail};


#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Headless simulator ticks per second (default density, 2 CAVs with front cameras).
    Sim(SimBenchArgs),
    /// Payload delivery between processes: iceoryx2 zero-copy against a Unix socket and TCP
    /// loopback (latency with 1 to 16 receivers, touching or not; memcpy ceiling; sustained streams).
    Throughput(ThroughputArgs),
    /// The driving model per call: features, prefill, one decision, one decoding step (p50/p90).
    Model(ModelBenchArgs),
    /// Every communication mode per decision: communication latency, the receiver's
    /// decision with the payload fused, per-tick cost and payload size (p50/p95).
    Comm(CommBenchArgs),
    /// Open-loop collaboration check: at moments where only a collaborator sees a
    /// scenario's hazard, every mode's decision against the privileged expert's and
    /// against driving alone (brake recall, false brakes, pedal error, caution).
    Collab(CollabBenchArgs),
    /// The paper's experiments as sweeps of `laco run` over seeds (JSON, Markdown, PNG).
    Suite(super::suite::SuiteArgs),
    /// The peer process of `bench throughput` (started by it, not by hand).
    #[command(hide = true)]
    ThroughputPeer(ThroughputPeerArgs),
}

#[derive(clap::Args, Debug)]
pub struct ThroughputArgs {
    /// Latency payload sizes, comma-separated, in B, KB (1000 B), KiB, MB or MiB.
    #[arg(long, value_parser = parse_sizes, default_value = "1KiB,64KiB,1MiB,8MiB,16MiB")]
    pub sizes: Sizes,
    /// Measured latency messages per size, touch and receiver count (default: 128 MiB
    /// worth, between 50 and 400; a tenth more are warm-up). The default run takes about a
    /// minute and a half on a 2-vCPU machine.
    #[arg(long)]
    pub iters: Option<usize>,
    /// Transports to measure (default: iceoryx2,uds,tcp; zenoh, Zenoh over TCP loopback, on
    /// request).
    #[arg(long, value_delimiter = ',', value_parser = parse_transport)]
    pub transports: Vec<laco_lab::bench::transport::Transport>,
    /// How the latency receivers read each payload: none (the first, middle and last byte),
    /// all (the runtime codec's CRC-32 over every byte, checked against the sender's), or
    /// both (every latency row measured with each, interleaved).
    #[arg(long, value_name = "none|all|both", value_parser = parse_touch, default_value = "both")]
    pub touch: laco_lab::bench::transport::TouchChoice,
    /// Receiver counts of the latency part, comma-separated, 1 to 16: that many receiver
    /// processes, each getting every message (one-way latency is the last one's). The
    /// sustained part uses 1 and the largest.
    #[arg(long, value_name = "LIST", value_parser = parse_receivers, default_value = "1,3,7", allow_negative_numbers = true)]
    pub receivers: Receivers,
    /// Seconds each sustained stream runs (per transport, receiver count and size); 0 skips
    /// the sustained part.
    #[arg(long, value_name = "S", value_parser = parse_secs, default_value = "2", allow_negative_numbers = true)]
    pub sustained_secs: f64,
    /// Payload sizes of the sustained part, as --sizes (default: the runtime's LACO, visual
    /// and naive-kv payloads, and 1 MiB).
    #[arg(long, value_name = "LIST", value_parser = parse_sizes, default_value = "14KB,19KB,210KB,1MiB")]
    pub sustained_sizes: Sizes,
    /// Rewrite every payload byte before each send (default: each buffer once, then only the checked bytes).
    #[arg(long)]
    pub write_payload: bool,
    /// Print {"results": [{"part", "transport", "bytes", "receivers", "touch", "p50_us",
    /// "p99_us", "gib_per_s", "msgs_per_s", "sent", "received", "dropped", ...}]} as JSON
    /// (every row has every field, null where it does not apply).
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct ThroughputPeerArgs {
    #[arg(long, value_parser = laco_bus::RunId::parse)]
    pub run_id: laco_bus::RunId,
    #[arg(long, value_parser = parse_transport)]
    pub transport: laco_lab::bench::transport::Transport,
    #[arg(long, value_parser = parse_part, default_value = "latency")]
    pub part: laco_lab::bench::transport::PeerPart,
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    #[arg(long, default_value_t = 1)]
    pub receivers: usize,
    #[arg(long)]
    pub connect: Option<String>,
}

/// A list of payload sizes in bytes.
#[derive(Debug, Clone)]
pub struct Sizes(pub Vec<usize>);

/// A list of receiver counts.
#[derive(Debug, Clone)]
pub struct Receivers(pub Vec<usize>);

fn parse_sizes(s: &str) -> Result<Sizes, laco_lab::bench::transport::BenchError> {
    laco_lab::bench::transport::parse_sizes(s).map(Sizes)
}

fn parse_receivers(s: &str) -> Result<Receivers, laco_lab::bench::transport::BenchError> {
    laco_lab::bench::transport::parse_receivers(s).map(Receivers)
}

fn parse_secs(s: &str) -> Result<f64, laco_lab::bench::transport::BenchError> {
    laco_lab::bench::transport::parse_secs(s)
}

fn parse_touch(s: &str) -> Result<laco_lab::bench::transport::TouchChoice, laco_lab::bench::transport::BenchError> {
    s.parse()
}

fn parse_part(s: &str) -> Result<laco_lab::bench::transport::PeerPart, laco_lab::bench::transport::BenchError> {
    s.parse()
}

fn parse_transport(s: &str) -> Result<laco_lab::bench::transport::Transport, laco_lab::bench::transport::BenchError> {
    s.parse()
}

#[derive(clap::Args, Debug)]
pub struct SimBenchArgs {
    /// Ticks to run.
    #[arg(long, default_value_t = 3000)]
    pub ticks: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print {"ticks_per_s": ..} and details as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct ModelBenchArgs {
    /// The driving model's folder (default: the built-in model).
    #[arg(long, value_name = "DIR")]
    pub model: Option<std::path::PathBuf>,
    /// Calls timed (over observations of the quick suite's first route, seed 0).
    #[arg(long, default_value_t = 200)]
    pub iters: usize,
    /// Print the numbers as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct CommBenchArgs {
    /// The driving model's folder (default: the built-in model).
    #[arg(long, value_name = "DIR")]
    pub model: Option<std::path::PathBuf>,
    /// Calls timed per mode (over both vehicles' observations of the quick suite's first
    /// route, seed 0, every 5th tick).
    #[arg(long, default_value_t = 100)]
    pub iters: usize,
    #[command(flatten)]
    pub laco: super::run::LacoArgs,
    /// Print the numbers as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct CollabBenchArgs {
    /// The driving model's folder (default: the built-in model).
    #[arg(long, value_name = "DIR")]
    pub model: Option<std::path::PathBuf>,
    /// Route suite whose routes are driven for moments (full, quick, smoke, a file, or
    /// generated:N:SEED).
    #[arg(long, default_value = "quick")]
    pub suite: String,
    /// World seeds, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    pub seeds: Vec<u64>,
    #[command(flatten)]
    pub laco: super::run::LacoArgs,
    /// Print the numbers as JSON.
    #[arg(long)]
    pub json: bool,
}

fn bench_collab(a: CollabBenchArgs) -> Result<ExitCode> {
    if a.seeds.is_empty() {
        bail!("--seeds: give at least one seed");
    }
    let opts = a.laco.options()?;
    let vla = std::sync::Arc::new(crate::inputs::load_vla(a.model.as_deref())?);
    let map = crate::inputs::load_map(None)?;
    let suite = crate::inputs::load_suite(&a.suite, &map)?;
    let rig = laco_sim::sensors::RigSpec::front();
    let mut moments = Vec::new();
    let mut caution = laco_lab::bench::collab::CautionSources::default();
    let progress = crate::output::Progress::new((suite.routes.len() * a.seeds.len()) as u64, "routes driven for moments");
    for (k, (r, &seed)) in suite.routes.iter().flat_map(|r| a.seeds.iter().map(move |s| (r, s))).enumerate() {
        let (found, sources) = laco_lab::bench::collab::moments(map.clone(), r, seed, &rig).with_context(|| format!("route {} seed {seed}", r.name))?;
        moments.extend(found);
        caution.add(&sources);
        progress.set(k as u64 + 1, (suite.routes.len() * a.seeds.len()) as u64);
    }
    progress.finish();
    let routes: std::collections::BTreeSet<&str> = moments.iter().map(|m| m.route.as_str()).collect();
    let r = laco_lab::bench::collab::bench_collab(&vla, &moments, &rig, &opts)?;
    let text = if a.json {
        let mut v = serde_json::to_value(&r)?;
        v["model"] = serde_json::Value::String(vla.fingerprint()?);
        v["suite"] = serde_json::Value::String(suite.name.clone());
        v["seeds"] = serde_json::to_value(&a.seeds)?;
        v["routes_with_moments"] = serde_json::to_value(&routes)?;
        v["caution_sources"] = serde_json::to_value(caution)?;
        serde_json::to_string_pretty(&v)? + "
"
    } else {
        use std::fmt::Write;
        let mut o = format!(
            "{} moments where only a collaborator sees a hazard ({} routes of {}, seeds {:?}; the label brakes at {}), model {}\n",
            r.moments,
            routes.len(),
            suite.name,
            a.seeds,
            r.label_brakes,
            vla.fingerprint()?
        );
        let _ = writeln!(
            o,
            "the hazard is in the model's object tokens at {:.1} % of them after the late-fusion merge, and in the sender's own object tokens at {:.1} %",
            100.0 * r.hazard_in_merged_tokens,
            100.0 * r.hazard_in_sender_tokens
        );
        let _ = writeln!(
            o,
            "observable labels: the sensor expert given the collaborators' detections brakes at {} (recall against it: \"vs shared\"), on its own sensor at {}; only the detections make it brake at {} (\"collab\")",
            r.shared_label_brakes, r.alone_label_brakes, r.collab_brakes
        );
        let _ = writeln!(
            o,
            "ticks where only the collaborators' detections make the sensor expert cautious: {}; its kerb walker is in what the vehicle remembers of them at {}, in the previous tick's shared detections at {}, in the nearest collaborator's object tokens at {} (laco-world-v10: its detections) and {} (laco-world-v11: what it remembers)",
            caution.ticks, caution.walker_known, caution.walker_shared_now, caution.walker_in_sender_tokens_v10, caution.walker_in_sender_tokens_v11
        );
        let _ = writeln!(o, "{:<11} {:>12} {:>10} {:>8} {:>12} {:>12} {:>18}", "mode", "brake recall", "vs shared", "collab", "false brakes", "pedal error", "caution vs alone");
        for m in &r.modes {
            let _ = writeln!(
                o,
                "{:<11} {:>12.3} {:>10.3} {:>8.3} {:>12.3} {:>12.3} {:>18.3}",
                m.mode.name(),
                m.brake_recall,
                m.shared_brake_recall,
                m.collab_brake_recall,
                m.false_brakes,
                m.pedal_error,
                m.caution
            );
        }
        o
    };
    crate::output::emit(&text)
}

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Collab(a) => bench_collab(a),
        BenchCommand::Suite(a) => super::suite::run(a),
        BenchCommand::Comm(a) => bench_comm(a),
        BenchCommand::Model(a) => bench_model(a),
        BenchCommand::Throughput(a) => bench_throughput(a),
        BenchCommand::ThroughputPeer(a) => {
            let args = laco_lab::bench::transport::PeerArgs {
                run_id: a.run_id,
                transport: a.transport,
                part: a.part,
                index: a.index,
                receivers: a.receivers,
                connect: a.connect,
            };
            laco_lab::bench::transport::run_peer(&args)?;
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Sim(a) => bench_sim(a),
    }
}

/// `laco bench comm`: each communication mode's latency, decision time and payload size.
fn bench_comm(a: CommBenchArgs) -> Result<ExitCode> {
    if a.iters == 0 {
        bail!("--iters must be at least 1");
    }
    let opts = a.laco.options()?;
    let vla = std::sync::Arc::new(crate::inputs::load_vla(a.model.as_deref())?);
    let map = crate::inputs::load_map(None)?;
    let suite = laco_sim::suite::Suite::load("quick", &map)?;
    let cfg = laco_lab::dataset::CollectConfig { every: 5, ..Default::default() };
    let scenes = laco_lab::eval::scenes(map, &suite.routes[0], 0, &cfg)?;
    let pairs = laco_lab::eval::tick_pairs(&scenes);
    let r = laco_lab::bench::agent::bench_comm(&vla, &pairs, &cfg.rig, a.iters, &opts)?;
    let text = if a.json {
        serde_json::to_string_pretty(&r)? + "\n"
    } else {
        use std::fmt::Write;
        let which = a.model.as_ref().map_or_else(|| "the built-in model".to_string(), |d| format!("model {}", d.display()));
        let mut o = format!("communication modes, {which} ({}), {} calls each (p50 / p95)\n", vla.fingerprint()?, r.calls);
        let _ = writeln!(o, "{:<10} {:>19} {:>19} {:>19} {:>10}", "mode", "comm latency ms", "decision ms", "tick ms", "payload KB");
        for m in &r.modes {
            let _ = writeln!(
                o,
                "{:<10} {:>8.2} / {:>8.2} {:>8.2} / {:>8.2} {:>8.2} / {:>8.2} {:>10.2}",
                m.mode.name(),
                m.comm_ms.p50,
                m.comm_ms.p95,
                m.decision_ms.p50,
                m.decision_ms.p95,
                m.tick_ms.p50,
                m.tick_ms.p95,
                m.payload_bytes.p50 / 1e3
            );
        }
        let _ = writeln!(o, "language / laco communication latency (p50): {:.1}x", r.language_over_laco);
        let _ = writeln!(o, "language sends {:.1} words per message (mean) against laco's {} latent steps; a latent step costs about a word's decoding, so the ratio follows words / latent steps", r.language_words, r.latent_steps);
        o
    };
    crate::output::emit(&text)
}

/// `laco bench model`: the driving model's feature, prefill, decision and decode times.
fn bench_model(a: ModelBenchArgs) -> Result<ExitCode> {
    if a.iters == 0 {
        bail!("--iters must be at least 1");
    }
    let vla = crate::inputs::load_vla(a.model.as_deref())?;
    let map = crate::inputs::load_map(None)?;
    let suite = laco_sim::suite::Suite::load("quick", &map)?;
    let cfg = laco_lab::dataset::CollectConfig { every: 5, ..Default::default() };
    let scenes = laco_lab::eval::scenes(map, &suite.routes[0], 0, &cfg)?;
    let r = laco_lab::bench::agent::bench_model(&vla, &scenes, &cfg.rig, a.iters)?;
    let text = if a.json {
        serde_json::to_string_pretty(&r)? + "\n"
    } else {
        let row = |name: &str, t: &laco_lab::bench::agent::Timing| format!("{name:<12} p50 {:>7.2} ms   p90 {:>7.2} ms\n", t.p50_ms, t.p90_ms);
        format!(
            "driving model: {} parameters, {:.0}-token decision prompt, {} calls\n{}{}{}{}",
            r.parameters,
            r.prompt_tokens,
            r.calls,
            row("features", &r.features),
            row("prefill", &r.prefill),
            row("decision", &r.decision),
            row("decode step", &r.decode_step)
        )
    };
    crate::output::emit(&text)
}

/// `laco bench throughput`: payload delivery per transport, size, receiver count and touch,
/// the memory-copy ceiling, and sustained streams.
fn bench_throughput(a: ThroughputArgs) -> Result<ExitCode> {
    use laco_lab::bench::transport::{BenchOptions, PeerCommand, run_bench};
    if a.iters == Some(0) {
        bail!("--iters must be at least 1");
    }
    let program = std::env::current_exe().context("finding the laco executable to start the benchmark peers")?;
    let peer = PeerCommand { program, args: vec!["bench".into(), "throughput-peer".into()] };
    let mut opts = BenchOptions {
        sizes: a.sizes.0,
        iters: a.iters,
        touch: a.touch,
        receivers: a.receivers.0,
        sustained_secs: a.sustained_secs,
        sustained_sizes: a.sustained_sizes.0,
        write_payload: a.write_payload,
        ..BenchOptions::new(peer)
    };
    if !a.transports.is_empty() {
        opts.transports = a.transports;
    }
    let report = run_bench(&opts)?;
    let text = if a.json { serde_json::to_string_pretty(&report)? + "\n" } else { report.table() };
    crate::output::emit(&text)
}

/// `laco bench sim`: simulator ticks per second on the quick suite's routes.
fn bench_sim(a: SimBenchArgs) -> Result<ExitCode> {
    if a.ticks == 0 {
        bail!("--ticks must be at least 1");
    }
    let map = crate::inputs::load_map(None)?;
    let r = laco_lab::bench::sim::bench_sim(map, a.ticks, a.seed).map_err(anyhow::Error::msg)?;
    let text = if a.json {
        serde_json::to_string_pretty(&r)? + "\n"
    } else {
        format!(
            "{:.0} ticks/s ({} ticks in {:.2} s; {:.0}x real time; {} CAVs x {} rays, {} vehicles, {} walkers, {} physics steps per tick; one thread)\n",
            r.ticks_per_s, r.ticks, r.seconds, r.realtime_factor, r.vehicles, r.rays_per_tick / r.vehicles.max(1), r.background_vehicles, r.walkers, r.physics_steps_per_tick
        )
    };
    crate::output::emit(&text)
}
