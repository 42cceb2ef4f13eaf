//! The orchestrator (`laco run`): for each route it creates the run's iceoryx2 services,
//! spawns `laco process simulator` and one `laco process agent` per vehicle from the same
//! binary, enforces
//! the V2V channel from payload headers alone (publishing delivery permits), injects process
//! faults, watches for dead agents, and collects the scored results. Every child is reaped
//! and the run's shared-memory files removed however the route ends.

pub mod channel;
pub mod live;
pub mod profile;
pub mod results;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use laco_proto::CommMode;
use laco_proto::ports::{OrchestratorEnds, Sizing};
use laco_proto::wire::{MAX_FLIPS, MAX_PERMITS, MAX_VEHICLES, PermitEntry, PermitHeader, PermitKind, READY_TICK, TruthEntry, TruthHeader, VehicleEnd, OrchToSimHeader};
use laco_bus::{Run, RunGuard, RunNode, WaitOutcome, Waiter};
use laco_sim::episode::{EpisodeConfig, RouteResult, VehicleMean};
use laco_sim::scoring::{MeanScore, RouteScore, Termination, mean_scores};
use laco_proto::Session;
use laco_sim::suite::RouteEntry;

use crate::orchestrator::channel::{Channel, ChannelConfig, ChannelStats, Damage, Fate, MessageInfo, StatsBuilder};
use crate::error::RunError;
use crate::orchestrator::profile::{Faults, ProcessFaultKind};

/// Everything a run needs, validated by the caller before any process starts.
#[derive(Clone, Debug, Serialize)]
pub struct RunOptions {
    pub episode: EpisodeConfig,
    pub comm: CommMode,
    /// The mode's options (`None`, written as null: not a model mode).
    pub comm_options: Option<laco_proto::CommOptions>,
    pub channel: ChannelConfig,
    pub faults: Faults,
    pub map: Option<PathBuf>,
    /// The driving model's folder for `DriverKind::Model` (`None`: the built-in model).
    pub model: Option<PathBuf>,
    /// That model's fingerprint (`laco_model::vla::Vla::fingerprint`) when a model drives,
    /// recorded in the results so they name the model that gave them.
    pub model_fingerprint: Option<String>,
    pub comm_timeout_s: f64,
    pub max_payload_bytes: usize,
    /// Where run directories (sessions, logs, results) go.
    pub work_dir: PathBuf,
    /// Keep a route's run directory after it ends normally. Otherwise it is removed then;
    /// it stays when a vehicle's agent crashed or timed out (for its log; a warning names
    /// the folder) and when the route fails, except when it was interrupted (Ctrl-C).
    pub keep_work_dir: bool,
    /// Record every route into `record/<route>.mcap`, from the JSON lines the processes
    /// write into `record/<route>/` (see `laco_proto::record`).
    pub record: Option<PathBuf>,
    /// Keep `record/<route>/` once the MCAP file is written (left out of the
    /// configuration when false, so deterministic run ids stay as they were).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub record_jsonl: bool,
    /// Serve every route's recording channels live on this Foxglove WebSocket server
    /// (`laco run --live`, [`live`]); not part of the configuration.
    #[serde(skip)]
    pub live: Option<std::sync::Arc<live::LiveServer>>,
    /// Leave wall-clock measurements (payload generation times, wall time, the run's process
    /// id) out of the results, so the same seed and configuration give byte-identical output.
    pub deterministic: bool,
    /// The binary to spawn children from (normally `std::env::current_exe()`).
    #[serde(skip)]
    pub program: PathBuf,
    /// The hosts the run is split across (`laco run --hosts`; none: one host). Where agents
    /// run changes no result, so it is not part of the configuration (a split run prints
    /// what the same run on one host prints).
    #[serde(skip)]
    pub hosts: Hosts,
}

/// Where a run's agents run (`laco run --hosts`): an iceoryx2 domain per host, joined by a
/// bridge per host ([`crate::bridge`]), vehicle v's agent on host v mod N. Host 0 is this
/// machine: the orchestrator, the simulator, the channel model and host 0's agents.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Hosts {
    /// Every host, host 0 first (empty: one host).
    pub hosts: Vec<HostKind>,
    /// Where host 0's bridge listens for the others (`tcp/HOST:PORT`; `None`: a free port
    /// of 127.0.0.1, for local hosts only).
    pub hub: Option<String>,
}

/// How a host of a split run runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HostKind {
    /// A domain of its own on this machine: `laco run` starts its bridge and agents.
    Local,
    /// Another machine, which joins each route with `laco host --hub ENDPOINT --host K`.
    Remote,
}

impl Hosts {
    /// How many hosts (1 for a run on one host).
    pub fn count(&self) -> usize {
        self.hosts.len().max(1)
    }

    /// Host `k`'s kind (host 0 and hosts past the list: local).
    pub fn kind(&self, k: usize) -> HostKind {
        self.hosts.get(k).copied().unwrap_or(HostKind::Local)
    }

    /// The host vehicle `v` of `vehicles` runs on.
    pub fn of_vehicle(&self, v: usize) -> usize {
        v % self.count()
    }
}

/// One vehicle's result on one route, with what the channel did to its messages.
#[derive(Clone, Debug, Serialize)]
pub struct VehicleRun {
    #[serde(flatten)]
    pub result: laco_sim::episode::VehicleResult,
    pub comm: ChannelStats,
}

#[derive(Clone, Debug, Serialize)]
pub struct RouteRun {
    pub route: String,
    pub hidden_hazard: bool,
    pub vehicles: Vec<VehicleRun>,
    pub scenarios: Vec<laco_sim::scenario::ScenarioOutcome>,
    pub run_id: String,
    pub wall_s: f64,
    pub ticks: u64,
}

/// A whole run.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    pub run_id: String,
    pub seed: u64,
    pub comm: CommMode,
    /// The mode's options (null: not a model mode).
    pub comm_options: Option<laco_proto::CommOptions>,
    /// The driving model's fingerprint (null when the rule-based expert drives).
    pub model: Option<String>,
    /// Same seed and configuration give byte-identical results (false with a measured latency).
    pub deterministic: bool,
    pub routes: Vec<RouteRun>,
    pub mean: MeanScore,
    pub per_vehicle: Vec<VehicleSummary>,
}

/// One vehicle over the whole run: its mean scores and its V2V traffic.
#[derive(Clone, Debug, Serialize)]
pub struct VehicleSummary {
    #[serde(flatten)]
    pub score: VehicleMean,
    /// Payloads it sent and their mean size, bytes.
    pub sent: u64,
    pub mean_payload_bytes: f64,
    /// Payloads delivered to it, and their communication latency (generation at the
    /// sender plus the channel's delay), mean and 95th percentile, ms.
    pub delivered: u64,
    pub mean_latency_ms: f64,
    pub p95_latency_ms: f64,
}

impl RunReport {
    pub fn new(run_id: String, opts: &RunOptions, mut routes: Vec<RouteRun>) -> Self {
        let run_id = if opts.deterministic {
            for r in &mut routes {
                r.run_id = String::new();
                r.wall_s = 0.0;
            }
            deterministic_id(opts)
        } else {
            run_id
        };
        let score = |v: &VehicleRun| RouteScore { rc: v.result.rc, is: v.result.is, ds: v.result.ds, success: v.result.success };
        let all: Vec<RouteScore> = routes.iter().flat_map(|r| r.vehicles.iter().map(score)).collect();
        let per_vehicle = (0..opts.episode.vehicles as u32)
            .map(|id| {
                let s: Vec<RouteScore> = routes.iter().flat_map(|r| r.vehicles.iter().filter(|v| v.result.id == id).map(score)).collect();
                let m = mean_scores(&s);
                let runs: Vec<&VehicleRun> = routes.iter().flat_map(|r| r.vehicles.iter().filter(|v| v.result.id == id)).collect();
                let lat: Vec<f64> = runs.iter().flat_map(|v| v.comm.latencies_ms.iter().copied()).collect();
                let sizes: Vec<u64> = runs.iter().flat_map(|v| v.comm.payload_sizes.iter().copied()).collect();
                let mean = |n: f64, d: usize| if d == 0 { 0.0 } else { n / d as f64 };
                VehicleSummary {
                    score: VehicleMean { id, ds: m.ds, rc: m.rc, is: m.is },
                    sent: sizes.len() as u64,
                    mean_payload_bytes: mean(sizes.iter().sum::<u64>() as f64, sizes.len()),
                    delivered: lat.len() as u64,
                    mean_latency_ms: mean(lat.iter().sum(), lat.len()),
                    p95_latency_ms: laco_common::stats::quantile(&lat, 0.95),
                }
            })
            .collect();
        Self {
            run_id,
            seed: opts.episode.seed,
            comm: opts.comm,
            comm_options: opts.comm_options.clone(),
            model: opts.model_fingerprint.clone(),
            deterministic: opts.deterministic && opts.channel.is_deterministic(),
            mean: mean_scores(&all),
            per_vehicle,
            routes,
        }
    }
}

/// A run id that depends only on the configuration (for deterministic output).
fn deterministic_id(opts: &RunOptions) -> String {
    let text = serde_json::to_string(opts).unwrap_or_default();
    let h = laco_common::hash::fnv1a_bytes(text.as_bytes());
    format!("laco_det_{h:016x}")
}

/// Children of one route; killed and reaped on drop, whatever happened.
struct Children {
    sim: Option<Child>,
    agents: Vec<Option<Child>>,
    /// Host k's bridge, when the run is split across hosts.
    bridges: Vec<Option<Child>>,
}

impl Children {
    fn kill_all(&mut self) {
        for c in self.agents.iter_mut().chain(std::iter::once(&mut self.sim)).chain(self.bridges.iter_mut()).flatten() {
            // SIGCONT first: a stopped (hung) child cannot die otherwise until continued.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGCONT);
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        self.sim = None;
        for a in self.agents.iter_mut().chain(self.bridges.iter_mut()) {
            *a = None;
        }
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        self.kill_all();
    }
}

fn spawn(program: &Path, args: &[String], log: &Path) -> Result<Child, RunError> {
    let err = std::fs::File::create(log).map_err(|e| RunError::Io { what: format!("{}", log.display()), source: e })?;
    let mut cmd = Command::new(program);
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(err))
        .spawn()
        .map_err(|e| RunError::Io { what: format!("spawning {} {}", program.display(), args.join(" ")), source: e })
}

/// A child that already exited during start-up, as an error carrying its log.
fn child_failed(children: &mut Children, dir: &Path) -> Option<RunError> {
    let log = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
    if let Some(c) = &mut children.sim {
        if let Ok(Some(status)) = c.try_wait() {
            return Some(RunError::Simulator(format!("exited during start-up ({status}): {}", log("sim.log").trim())));
        }
    }
    for (v, slot) in children.agents.iter_mut().enumerate() {
        if let Some(c) = slot {
            if let Ok(Some(status)) = c.try_wait() {
                return Some(RunError::Setup(format!("agent {v} exited during start-up ({status}): {}", log(&format!("agent{v}.log")).trim())));
            }
        }
    }
    for (k, slot) in children.bridges.iter_mut().enumerate() {
        if let Some(c) = slot {
            if let Ok(Some(status)) = c.try_wait() {
                return Some(RunError::Setup(format!("the bridge of host {k} exited during start-up ({status}): {}", log(&format!("bridge{k}.log")).trim())));
            }
        }
    }
    None
}

/// Samples a receiver may hold waiting for their permit: the channel's expiry in ticks, plus slack.
pub fn max_held(channel: &ChannelConfig, tick_s: f64) -> usize {
    (channel.expiry_s / tick_s).ceil() as usize + 2
}

/// Runs one route with its processes.
pub fn run_route(opts: &RunOptions, entry: &RouteEntry) -> Result<RouteRun, RunError> {
    let n = opts.episode.vehicles;
    if n == 0 || n > MAX_VEHICLES {
        return Err(RunError::Setup(format!("--vehicles must be 1 to {MAX_VEHICLES}")));
    }
    let started = Instant::now();
    let guard = RunGuard::generate()?;
    let run: Run = guard.run().clone();
    let run_id = run.id().to_string();
    let node = run.node("orch")?;
    let dir = opts.work_dir.join(&run_id);
    std::fs::create_dir_all(&dir).map_err(|e| RunError::Io { what: format!("{}", dir.display()), source: e })?;
    let result = drive_route(opts, entry, started, guard, node, &dir);
    // A route the user interrupted leaves nothing behind: its logs explain no failure.
    if matches!(result, Err(RunError::Interrupted)) && !opts.keep_work_dir {
        let _ = std::fs::remove_dir_all(&dir);
    }
    result
}

/// The latest receive counters each agent reported with its control.
fn read_counts(ports: &OrchestratorEnds, counts: &mut [(u64, u64, u64)]) -> Result<(), RunError> {
    for (v, sub) in ports.ctrl_subs.iter().enumerate() {
        sub.drain(|s| {
            let c = s.header();
            counts[v] = (c.counts.accepted, c.counts.rejected, c.counts.missing);
        })?;
    }
    Ok(())
}

/// Phase 1: the session every child reads (and, with `--record`, the route's recording
/// folder with a copy of it).
fn write_session(opts: &RunOptions, entry: &RouteEntry, run_id: &str, dir: &Path, held: usize) -> Result<(Session, PathBuf), RunError> {
    let hosts = opts.hosts.count();
    let split = hosts > 1;
    let mut session = Session {
        run_id: run_id.to_string(),
        map: opts.map.clone(),
        route: entry.clone(),
        episode: opts.episode.clone(),
        comm: opts.comm,
        comm_options: opts.comm_options.clone(),
        comm_timeout_s: opts.comm_timeout_s,
        max_payload_bytes: opts.max_payload_bytes,
        max_held_payloads: held,
        results: dir.join("sim_results.json"),
        model: opts.model.clone(),
        // A live view reads the simulator's tick records: recorded into the route's
        // process folder when nothing else asks for them.
        record: opts.record.as_ref().map(|d| d.join(&entry.name)).or_else(|| opts.live.as_ref().map(|_| dir.join("live-record"))),
        signal_offsets_s: Vec::new(),
        placement: if split { (0..opts.episode.vehicles).map(|v| opts.hosts.of_vehicle(v) as u32).collect() } else { Vec::new() },
        hub: match (&opts.hosts.hub, split) {
            (_, false) => None,
            (Some(hub), true) => Some(hub.clone()),
            (None, true) => Some(laco_bus::net::free_loopback_endpoint()?),
        },
    };
    session.signal_offsets_s = session.episode_signal_offsets()?;
    let path = dir.join("session.json");
    session.save(&path)?;
    if let Some(rd) = &session.record {
        std::fs::create_dir_all(rd).map_err(|e| RunError::Setup(format!("--record: cannot create {}: {e}", rd.display())))?;
        session.save(&rd.join(laco_proto::record::SESSION))?;
    }
    Ok((session, path))
}

/// Phase 2: the simulator, the bridges of a run split across hosts (host 0's first, each
/// linked before the next starts), and one agent per vehicle in its host's domain, from
/// the same binary. `run_ids[k]` is host k's iceoryx2 run (`run_ids[0]`: domain 0's). A
/// remote host starts its own bridge and agents (`laco host`): nothing is spawned for it.
fn spawn_children(opts: &RunOptions, session: &Session, run_ids: &[String], session_path: &Path, dir: &Path) -> Result<Children, RunError> {
    let sp = session_path.display().to_string();
    let mut children = Children { sim: None, agents: Vec::new(), bridges: Vec::new() };
    let sim_args = ["process".into(), "simulator".into(), "--run-id".into(), run_ids[0].clone(), "--session".into(), sp.clone()];
    children.sim = Some(spawn(&opts.program, &sim_args, &dir.join("sim.log"))?);
    if !session.placement.is_empty() {
        for (k, id) in run_ids.iter().enumerate() {
            if opts.hosts.kind(k) == HostKind::Remote {
                children.bridges.push(None);
                continue;
            }
            let args = ["process".into(), "bridge".into(), "--host".into(), k.to_string(), "--run-id".into(), id.clone(), "--session".into(), sp.clone()];
            let log = dir.join(format!("bridge{k}.log"));
            children.bridges.push(Some(spawn(&opts.program, &args, &log)?));
            await_bridge(&mut children, k, session_path, &log)?;
        }
    }
    for v in 0..opts.episode.vehicles {
        let host = session.placement.get(v).copied().unwrap_or(0) as usize;
        if opts.hosts.kind(host) == HostKind::Remote {
            children.agents.push(None);
            continue;
        }
        let id = run_ids.get(host).ok_or_else(|| RunError::Setup(format!("vehicle {v} is placed on host {host}, but the run has {} host(s)", run_ids.len())))?;
        let args = ["process".into(), "agent".into(), "--vehicle".into(), v.to_string(), "--run-id".into(), id.clone(), "--session".into(), sp.clone()];
        children.agents.push(Some(spawn(&opts.program, &args, &dir.join(format!("agent{v}.log")))?));
    }
    Ok(children)
}

/// Waits until host `k`'s bridge is linked and has its ports ([`crate::bridge::ready_file`]).
fn await_bridge(children: &mut Children, k: usize, session_path: &Path, log: &Path) -> Result<(), RunError> {
    let ready = crate::bridge::ready_file(session_path, k as u32);
    let since = Instant::now();
    while !ready.exists() {
        if let Some(Some(c)) = children.bridges.get_mut(k) {
            if let Ok(Some(status)) = c.try_wait() {
                let text = std::fs::read_to_string(log).unwrap_or_default();
                return Err(RunError::Setup(format!("the bridge of host {k} exited during start-up ({status}): {}", text.trim())));
            }
        }
        if since.elapsed() > Duration::from_secs(60) {
            return Err(RunError::Setup(format!("the bridge of host {k} was not linked within 60 s (its log: {})", log.display())));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// Phase 3, the start-up handshake: waits until the simulator and every agent have their
/// ports (each announces [`READY_TICK`]), so no message is published before its
/// subscribers exist; then tells the simulator to start.
fn handshake(ports: &OrchestratorEnds, waiter: &Waiter, children: &mut Children, dir: &Path) -> Result<(), RunError> {
    let mut ready_sim = false;
    let mut ready_agents = vec![false; ports.ctrl_subs.len()];
    let since = Instant::now();
    loop {
        ports.truth_sub.drain(|s| ready_sim |= s.header().tick == READY_TICK)?;
        for (v, sub) in ports.ctrl_subs.iter().enumerate() {
            sub.drain(|s| ready_agents[v] |= s.header().tick == READY_TICK)?;
        }
        if ready_sim && ready_agents.iter().all(|&r| r) {
            break;
        }
        if let Some(e) = child_failed(children, dir) {
            return Err(e);
        }
        if since.elapsed() > Duration::from_secs(60) {
            let elsewhere: Vec<usize> = (0..ready_agents.len()).filter(|&v| !ready_agents[v] && children.agents.get(v).is_some_and(|c| c.is_none())).collect();
            let hint = if elsewhere.is_empty() { String::new() } else { format!("; vehicles {elsewhere:?} run on another host: has `laco host` joined there?") };
            return Err(RunError::Setup(format!("processes did not come up within 60 s (simulator ready: {ready_sim}, agents: {ready_agents:?}){hint}")));
        }
        if waiter.wait(Duration::from_millis(100))? == WaitOutcome::Interrupted {
            return Err(RunError::Interrupted);
        }
    }
    ports.to_sim_pub.publish(OrchToSimHeader::start(), &[])?;
    Ok(())
}

/// The simulator's exit status as the route's error, with its log.
fn sim_failed(status: std::process::ExitStatus, dir: &Path) -> RunError {
    let log = std::fs::read_to_string(dir.join("sim.log")).unwrap_or_default();
    RunError::Simulator(format!("{status}: {}", log.trim()))
}

/// What the orchestrator tracks during a route's tick loop.
struct Enforcer<'o> {
    opts: &'o RunOptions,
    n: usize,
    held: usize,
    channel: Channel,
    /// Connected vehicles' ground truth of recent ticks (where a receiver was when a message was sent).
    history: BTreeMap<u64, [TruthEntry; MAX_VEHICLES]>,
    /// Per receiver: (tick it may consume it, the permit entry), decided but not yet published.
    schedule: Vec<Vec<(u64, PermitEntry)>>,
    stats: Vec<StatsBuilder>,
    /// Per vehicle: the receive counters its agent last reported (accepted, rejected, missing).
    counts: Vec<(u64, u64, u64)>,
    dead: Vec<bool>,
    crashed: Vec<bool>,
    active: Vec<bool>,
    faults_done: Vec<bool>,
    last_tick: u64,
    v2v_log: Option<laco_proto::record::LineWriter>,
    live: Option<live::LiveFeed>,
}

impl<'o> Enforcer<'o> {
    fn new(opts: &'o RunOptions, held: usize, v2v_log: Option<laco_proto::record::LineWriter>) -> Self {
        let n = opts.episode.vehicles;
        Enforcer {
            opts,
            n,
            held,
            channel: Channel::new(opts.channel.clone(), opts.episode.timing.tick_s(), opts.episode.seed ^ 0xc0ffee),
            history: BTreeMap::new(),
            schedule: vec![Vec::new(); n],
            stats: vec![StatsBuilder::default(); n],
            counts: vec![(0, 0, 0); n],
            dead: vec![false; n],
            crashed: vec![false; n],
            active: vec![true; n],
            faults_done: vec![false; opts.faults.processes.len()],
            last_tick: 0,
            v2v_log,
            live: None,
        }
    }

    /// Phase 4, the tick loop: until the simulator says the route is done (or exits), each
    /// wake-up reaps dead agents, then handles every new truth ([`Enforcer::on_truth`]),
    /// then reads the agents' receive counters.
    fn tick_loop(&mut self, ports: &OrchestratorEnds, waiter: &Waiter, children: &mut Children, dir: &Path) -> Result<(), RunError> {
        let mut finished = false;
        while !finished {
            match waiter.wait(Duration::from_millis(200))? {
                WaitOutcome::Interrupted => return Err(RunError::Interrupted),
                WaitOutcome::TimedOut | WaitOutcome::Ready => {}
            }
            self.reap_agents(ports, children)?;
            // A simulator that has exited normally may have published truths (the last one
            // included) and the agents messages that are not read yet: read them all first, or
            // a loaded machine would end the run a tick early (seen as one message and one tick
            // fewer in deterministic results).
            let mut sim_exited = false;
            if let Some(c) = &mut children.sim {
                if let Ok(Some(status)) = c.try_wait() {
                    children.sim = None;
                    if !status.success() {
                        return Err(sim_failed(status, dir));
                    }
                    sim_exited = true;
                }
            }
            let mut truths = Vec::new();
            ports.truth_sub.drain(|s| {
                if s.header().tick != READY_TICK {
                    truths.push(*s.header())
                }
            })?;
            for t in truths {
                finished |= self.on_truth(&t, ports, children)?;
            }
            read_counts(ports, &mut self.counts)?;
            if let Some(l) = self.live.as_mut() {
                l.pump();
            }
            if sim_exited {
                break;
            }
        }
        Ok(())
    }

    /// Dead children: an agent that exits while its vehicle drives has crashed (the
    /// simulator is told). One that exits successfully has read its vehicle's end from the
    /// simulator, whose truth saying so may simply not have been read here yet: not a crash.
    fn reap_agents(&mut self, ports: &OrchestratorEnds, children: &mut Children) -> Result<(), RunError> {
        for (k, slot) in children.bridges.iter_mut().enumerate() {
            let Some(c) = slot else { continue };
            if let Ok(Some(status)) = c.try_wait() {
                *slot = None;
                tracing::warn!(host = k, "the bridge of host {k} exited ({status}): its vehicles will end with a communication timeout");
            }
        }
        let mut ended = OrchToSimHeader::vehicles_ended();
        for (v, slot) in children.agents.iter_mut().enumerate() {
            let Some(c) = slot else { continue };
            if let Ok(Some(status)) = c.try_wait() {
                *slot = None;
                if status.success() {
                    self.dead[v] = true;
                } else if self.active[v] && !self.dead[v] {
                    tracing::warn!(vehicle = v, "agent exited while driving ({status})");
                    self.dead[v] = true;
                    self.crashed[v] = true;
                    ended.push(v as u32, VehicleEnd::AgentCrashed);
                }
            }
        }
        if ended.count > 0 {
            ports.to_sim_pub.publish(ended, &[])?;
        }
        Ok(())
    }

    /// One tick's truth: remember where everyone was, inject the process faults due, decide
    /// the fate of the messages sent during the previous tick, publish this tick's permits.
    /// Returns whether the route is done.
    fn on_truth(&mut self, t: &TruthHeader, ports: &OrchestratorEnds, children: &Children) -> Result<bool, RunError> {
        self.last_tick = t.tick;
        self.history.insert(t.tick, t.entries);
        while self.history.len() > self.held + 4 {
            self.history.pop_first();
        }
        for v in 0..self.n {
            self.active[v] = t.entries[v].active == 1 && !self.dead[v];
        }
        self.inject_faults(t, children);
        self.route_messages(t, ports)?;
        self.publish_permits(t, ports)?;
        Ok(t.done == 1)
    }

    /// Process faults due by the truth's time: SIGKILL (kill) or SIGSTOP (hang) to an agent.
    fn inject_faults(&mut self, t: &TruthHeader, children: &Children) {
        for (k, f) in self.opts.faults.processes.iter().enumerate() {
            if self.faults_done[k] || t.time_s < f.at_s {
                continue;
            }
            self.faults_done[k] = true;
            let target = match (f.vehicle, f.host) {
                (Some(v), _) => children.agents.get(v as usize),
                (None, Some(h)) => children.bridges.get(h as usize),
                (None, None) => None,
            };
            if let Some(Some(c)) = target {
                let sig = match f.kind {
                    ProcessFaultKind::Kill => libc::SIGKILL,
                    ProcessFaultKind::Hang => libc::SIGSTOP,
                };
                tracing::info!(vehicle = f.vehicle, host = f.host, ?f.kind, at_s = t.time_s, "injecting a process fault");
                unsafe {
                    libc::kill(c.id() as i32, sig);
                }
            }
        }
    }

    /// The messages sent since the last truth, from their headers alone, in a fixed order
    /// (tick, sender, sequence), so the channel's random draws do not depend on arrival.
    fn read_messages(&self, ports: &OrchestratorEnds) -> Result<Vec<MessageInfo>, RunError> {
        let mut msgs: Vec<MessageInfo> = Vec::new();
        for (sender, sub) in &ports.v2v_subs {
            sub.drain(|s| {
                let h = s.header();
                if h.sender == *sender {
                    msgs.push(MessageInfo {
                        sender: h.sender,
                        seq: h.seq,
                        tick: h.tick,
                        bytes: s.len(),
                        // Measured on the wall clock: left out of deterministic results.
                        generation_s: if self.opts.deterministic { 0.0 } else { h.generation_ns as f64 * 1e-9 },
                        sender_pos: [h.pose[0], h.pose[1]],
                    });
                }
            })?;
        }
        msgs.sort_by_key(|m| (m.tick, m.sender, m.seq));
        Ok(msgs)
    }

    /// Decides each message's fate for each receiver (the channel model), counts it, records
    /// it, and schedules the receiver's permit for the tick it may consume it.
    fn route_messages(&mut self, t: &TruthHeader, ports: &OrchestratorEnds) -> Result<(), RunError> {
        for m in &self.read_messages(ports)? {
            self.stats[m.sender as usize].sent(m.bytes);
            let tx = self.channel.transmit(m);
            let Some(at_send) = self.history.get(&m.tick) else { continue };
            for r in 0..self.n {
                // Whether the receiver drove when the message was sent decides, not when
                // this process noticed that a finished agent exited (a wall-clock race
                // that made deterministic results differ by a delivery under load).
                if r == m.sender as usize || self.crashed[r] || at_send[r].active == 0 {
                    continue;
                }
                let fate = self.channel.fate(m, tx, r as u32, [at_send[r].x, at_send[r].y]);
                let latency_ms = (m.generation_s + if let Fate::Deliver { delay_s, .. } = &fate { *delay_s } else { 0.0 }) * 1e3;
                self.stats[r].received(&fate, latency_ms);
                if self.v2v_log.is_some() || self.live.is_some() {
                    let record = v2v_record(m, r as u32, &fate, latency_ms);
                    if let Some(log) = self.v2v_log.as_mut() {
                        log.write(&record)?;
                    }
                    if let Some(l) = self.live.as_mut() {
                        l.v2v(&record);
                    }
                }
                let (at, e) = permit_for(m, &fate, t.tick);
                self.schedule[r].push((at, e));
            }
        }
        Ok(())
    }

    /// This tick's permit for every driving vehicle (empty ones too: they release it).
    fn publish_permits(&mut self, t: &TruthHeader, ports: &OrchestratorEnds) -> Result<(), RunError> {
        for r in 0..self.n {
            if !self.active[r] {
                self.schedule[r].clear();
                continue;
            }
            let mut p = PermitHeader { tick: t.tick, vehicle: r as u32, ..PermitHeader::default() };
            let mut later = Vec::new();
            for (at, e) in self.schedule[r].drain(..) {
                if at <= t.tick && (p.count as usize) < MAX_PERMITS {
                    p.entries[p.count as usize] = e;
                    p.count += 1;
                } else {
                    later.push((at, e));
                }
            }
            self.schedule[r] = later;
            ports.permit_pubs[r].publish(p, &[])?;
        }
        Ok(())
    }

    /// Each vehicle's scored result with what the channel did to its messages.
    fn vehicle_runs(&self, result: Vec<laco_sim::episode::VehicleResult>) -> Vec<VehicleRun> {
        result
            .into_iter()
            .map(|r| {
                let v = r.id as usize;
                let mut s = self.stats.get(v).cloned().unwrap_or_default();
                let (_, rejected, missing) = self.counts.get(v).copied().unwrap_or_default();
                s.rejected_corrupt = rejected;
                s.lost += missing;
                s.delivered = s.delivered.saturating_sub(missing);
                VehicleRun { result: r, comm: s.finish() }
            })
            .collect()
    }
}

/// The recording line of one message's fate at one receiver.
fn v2v_record(m: &MessageInfo, receiver: u32, fate: &Fate, latency_ms: f64) -> laco_proto::record::V2vRecord {
    let (name, at_tick) = match fate {
        Fate::Deliver { at_tick, .. } => ("deliver", Some(*at_tick)),
        Fate::OutOfRange => ("out_of_range", None),
        Fate::Lost => ("lost", None),
        Fate::Expired => ("expired", None),
    };
    laco_proto::record::V2vRecord { tick: m.tick, sender: m.sender, receiver, seq: m.seq, bytes: m.bytes as u64, fate: name.into(), at_tick, latency_ms }
}

/// The permit entry of a message's fate, and the tick from which the receiver may use it
/// (a discard is published at once: the receiver releases the message).
fn permit_for(m: &MessageInfo, fate: &Fate, now: u64) -> (u64, PermitEntry) {
    let mut e = PermitEntry { sender: m.sender, seq: m.seq, kind: PermitKind::Discard as u32, ..PermitEntry::default() };
    let Fate::Deliver { at_tick, delay_s, damage } = fate else { return (now, e) };
    e.delay_ns = (delay_s * 1e9) as u64;
    match damage {
        None => e.kind = PermitKind::Deliver as u32,
        Some(Damage::Truncate(len)) => {
            e.kind = PermitKind::DeliverTruncated as u32;
            e.param = *len;
        }
        Some(Damage::Flip(at)) => {
            e.kind = PermitKind::DeliverFlipped as u32;
            e.param = at.len().min(MAX_FLIPS) as u64;
            for (slot, &a) in e.flips.iter_mut().zip(at) {
                *slot = a;
            }
        }
    }
    (*at_tick, e)
}

/// Phase 5: the simulator writes its results and exits (within 30 s of the last tick).
fn await_sim_exit(children: &mut Children, dir: &Path) -> Result<(), RunError> {
    let deadline = Instant::now() + Duration::from_secs(30);
    while let Some(c) = &mut children.sim {
        match c.try_wait() {
            Ok(Some(status)) => {
                children.sim = None;
                if !status.success() {
                    return Err(sim_failed(status, dir));
                }
            }
            _ if Instant::now() > deadline => return Err(RunError::Simulator("did not exit after the last tick".into())),
            _ => std::thread::sleep(Duration::from_millis(10)),
        }
    }
    Ok(())
}

/// The body of `run_route`, once the run's folder exists, in its phases: the session and
/// every service of the route (1, `laco_proto::ports`), the children (2), the handshake
/// (3), the tick loop (4), shutdown and results (5). Every child is reaped when it returns,
/// whatever it returns.
fn drive_route(opts: &RunOptions, entry: &RouteEntry, started: Instant, guard: RunGuard, node: RunNode, dir: &Path) -> Result<RouteRun, RunError> {
    let run_id = guard.run().id().to_string();
    let held = max_held(&opts.channel, opts.episode.timing.tick_s());
    let (session, session_path) = write_session(opts, entry, &run_id, dir, held)?;
    let ports = OrchestratorEnds::create(&node, &Sizing::of(&session))?;
    let v2v_log = match &session.record {
        Some(rd) => Some(laco_proto::record::LineWriter::create(&rd.join(laco_proto::record::V2V))?),
        None => None,
    };
    // The other hosts' domains, removed with the route however it ends (after the children,
    // which are dropped first).
    let hosts: Vec<RunGuard> = (1..opts.hosts.count()).map(|_| RunGuard::generate()).collect::<Result<_, _>>()?;
    let run_ids: Vec<String> = std::iter::once(run_id.clone()).chain(hosts.iter().map(|g| g.run().id().to_string())).collect();
    let mut children = spawn_children(opts, &session, &run_ids, &session_path, dir)?;
    let waiter = Waiter::new(&node)?;
    let truth_wakeup = waiter.attach(&ports.truth_sub)?;
    let ctrl_wakeups: Vec<_> = ports.ctrl_subs.iter().map(|c| waiter.attach(c)).collect::<Result<_, _>>()?;
    handshake(&ports, &waiter, &mut children, dir)?;
    let mut enforcer = Enforcer::new(opts, held, v2v_log);
    if let (Some(server), Some(rd)) = (&opts.live, &session.record) {
        let map = session.load_map().map_err(|e| RunError::Setup(format!("--live: the session's map: {e}")))?;
        server.begin_route(session.episode.vehicles, &map);
        enforcer.live = Some(live::LiveFeed::new(server.clone(), &rd.join(laco_proto::record::TICKS), session.episode.rig.clone()));
    }
    enforcer.tick_loop(&ports, &waiter, &mut children, dir)?;
    await_sim_exit(&mut children, dir)?;
    if let Some(l) = enforcer.live.as_mut() {
        l.pump();
    }
    read_counts(&ports, &mut enforcer.counts)?;
    children.kill_all();
    if let Some(log) = enforcer.v2v_log.take() {
        log.finish()?;
    }
    let text = std::fs::read_to_string(&session.results).map_err(|e| RunError::Io { what: format!("{}", session.results.display()), source: e })?;
    let result: RouteResult = serde_json::from_str(&text).map_err(|e| RunError::Simulator(format!("unreadable results: {e}")))?;
    let vehicles = enforcer.vehicle_runs(result.vehicles);
    let last_tick = enforcer.last_tick;
    drop(ctrl_wakeups);
    drop(truth_wakeup);
    drop(waiter);
    drop(ports);
    drop(node);
    guard.cleanup()?;
    for g in hosts {
        g.cleanup()?;
    }
    let troubled = vehicles.iter().any(|v| matches!(v.result.termination, Termination::AgentCrashed | Termination::CommTimeout));
    if troubled {
        tracing::warn!(dir = %dir.display(), "a vehicle's agent crashed or timed out: its log is kept");
    } else if !opts.keep_work_dir {
        if let Err(e) = std::fs::remove_dir_all(dir) {
            // The route is scored: a folder that cannot be removed is no reason to lose that.
            tracing::warn!(dir = %dir.display(), "could not remove the route's process folder: {e}");
        }
    }
    let run = RouteRun {
        route: result.route,
        hidden_hazard: result.hidden_hazard,
        vehicles,
        scenarios: result.scenarios,
        run_id,
        wall_s: started.elapsed().as_secs_f64(),
        ticks: last_tick,
    };
    if let (Some(rd), Some(_)) = (&session.record, &opts.record) {
        write_mcap(rd, &run)?;
        if !opts.record_jsonl
            && let Err(e) = std::fs::remove_dir_all(rd)
        {
            // The MCAP file holds everything: a folder left behind is no reason to fail.
            tracing::warn!(dir = %rd.display(), "could not remove the recording's JSON lines: {e}");
        }
    }
    Ok(run)
}

/// The route's recording folder `rd` and its score as one MCAP file beside the folder,
/// `<route>.mcap` (`laco_proto::record::mcap`). The score leaves out what differs between
/// runs of the same seed (the run's id, its wall time).
fn write_mcap(rd: &Path, run: &RouteRun) -> Result<(), RunError> {
    let score = serde_json::json!({"route": run.route, "hidden_hazard": run.hidden_hazard, "ticks": run.ticks, "vehicles": run.vehicles, "scenarios": run.scenarios});
    let out = rd.parent().unwrap_or(rd).join(format!("{}.mcap", run.route));
    laco_proto::record::mcap::write_route(rd, &score, &out)?;
    Ok(())
}
