//! The orchestrator (`laco run`): for each route it creates the run's iceoryx2 services,
//! spawns `laco sim --serve` and one `laco agent` per vehicle from the same binary, enforces
//! the V2V channel from payload headers alone (publishing delivery permits), injects process
//! faults, watches for dead agents, and collects the scored results. Every child is reaped
//! and the run's shared-memory files removed however the route ends.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use laco_proto::CommMode;
use laco_proto::payload::PayloadHeader;
use laco_proto::wire::{
    ControlMsg, MAX_FLIPS, MAX_PERMITS, MAX_VEHICLES, ObsHeader, PermitEntry, PermitHeader, PermitKind, READY_TICK, TruthEntry, TruthHeader,
    VehicleEnd, VehicleEndHeader, service,
};
use laco_bus::{Run, RunGuard, RunNode, SliceChannel, SliceChannelConfig, WaitOutcome, Waiter};
use laco_sim::episode::{EpisodeConfig, RouteResult, VehicleMean};
use laco_sim::scoring::{MeanScore, RouteScore, Termination, mean_scores};
use laco_proto::Session;
use laco_sim::suite::RouteEntry;

use crate::channel::{Channel, ChannelConfig, ChannelStats, Damage, Fate, MessageInfo, StatsBuilder};
use crate::error::RunError;
use crate::profile::{Faults, ProcessFaultKind};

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
    /// Record every route into `record/<route>/` (see `laco_sim::record`).
    pub record: Option<PathBuf>,
    /// Leave wall-clock measurements (payload generation times, wall time, the run's process
    /// id) out of the results, so the same seed and configuration give byte-identical output.
    pub deterministic: bool,
    /// The binary to spawn children from (normally `std::env::current_exe()`).
    #[serde(skip)]
    pub program: PathBuf,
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
}

impl Children {
    fn kill_all(&mut self) {
        for c in self.agents.iter_mut().chain(std::iter::once(&mut self.sim)).flatten() {
            // SIGCONT first: a stopped (hung) child cannot die otherwise until continued.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGCONT);
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        self.sim = None;
        for a in &mut self.agents {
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

/// The body of `run_route`, once the run's folder exists: services, children, the tick
/// loop and the results. Every child is reaped when it returns, whatever it returns.
fn drive_route(opts: &RunOptions, entry: &RouteEntry, started: Instant, guard: RunGuard, node: RunNode, dir: &Path) -> Result<RouteRun, RunError> {
    let n = opts.episode.vehicles;
    let tick_s = opts.episode.timing.tick_s();
    let run_id = guard.run().id().to_string();

    // Services, sized before anyone opens them.
    let small = |subs: usize| SliceChannelConfig { max_slice_len: 1, max_subscribers: subs, subscriber_buffer: 4, ..SliceChannelConfig::default() };
    let obs_cfg = SliceChannelConfig { max_slice_len: 4 << 20, max_subscribers: 1, ..SliceChannelConfig::default() };
    let held = max_held(&opts.channel, tick_s);
    let sends = opts.comm != CommMode::Noncollab;
    let v2v_cfg = SliceChannelConfig {
        max_slice_len: opts.max_payload_bytes,
        max_subscribers: n.max(2),
        subscriber_buffer: held + 2,
        subscriber_max_borrowed: held + 2,
        ..SliceChannelConfig::default()
    };
    let mut keep_obs = Vec::new();
    let mut ctrl_subs = Vec::new();
    let mut permit_pubs = Vec::new();
    let mut v2v_subs = Vec::new();
    let mut keep = Vec::new();
    let mut keep_v2v = Vec::new();
    for v in 0..n as u32 {
        keep_obs.push(SliceChannel::<ObsHeader>::create(&node, &service::obs(v), &obs_cfg)?);
        let ctrl = SliceChannel::<ControlMsg>::create(&node, &service::ctrl(v), &small(2))?;
        ctrl_subs.push(ctrl.subscriber()?);
        keep.push(ctrl);
        let permits = SliceChannel::<PermitHeader>::create(&node, &service::deliver(v), &small(1))?;
        permit_pubs.push(permits.publisher()?);
        if sends {
            let ch = SliceChannel::<PayloadHeader>::create(&node, &service::v2v(v), &v2v_cfg)?;
            v2v_subs.push((v, ch.subscriber()?));
            keep_v2v.push(ch);
        }
    }
    let truth = SliceChannel::<TruthHeader>::create(&node, service::TRUTH, &small(1))?;
    let truth_sub = truth.subscriber()?;
    let to_sim = SliceChannel::<VehicleEndHeader>::create(&node, service::ORCH_TO_SIM, &small(1))?;
    let to_sim_pub = to_sim.publisher()?;

    // The session every child reads.
    let session = Session {
        run_id: run_id.clone(),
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
        record: opts.record.as_ref().map(|d| d.join(&entry.name)),
    };
    let session_path = dir.join("session.json");
    session.save(&session_path)?;
    let mut v2v_log = match &session.record {
        Some(rd) => {
            std::fs::create_dir_all(rd).map_err(|e| RunError::Setup(format!("--record: cannot create {}: {e}", rd.display())))?;
            session.save(&rd.join(laco_sim::record::SESSION))?;
            Some(laco_sim::record::LineWriter::create(&rd.join(laco_sim::record::V2V))?)
        }
        None => None,
    };
    let sp = session_path.display().to_string();
    let mut children = Children { sim: None, agents: Vec::new() };
    children.sim = Some(spawn(&opts.program, &["sim".into(), "--serve".into(), "--run-id".into(), run_id.clone(), "--session".into(), sp.clone()], &dir.join("sim.log"))?);
    for v in 0..n {
        let args = ["agent".into(), "--vehicle".into(), v.to_string(), "--run-id".into(), run_id.clone(), "--session".into(), sp.clone()];
        children.agents.push(Some(spawn(&opts.program, &args, &dir.join(format!("agent{v}.log")))?));
    }

    let waiter = Waiter::new(&node)?;
    let _t = waiter.attach(&truth_sub)?;
    let _c: Vec<_> = ctrl_subs.iter().map(|c| waiter.attach(c)).collect::<Result<_, _>>()?;
    // Start-up handshake: wait until the simulator and every agent have their ports, so no
    // message is published before its subscribers exist; then let the simulator start.
    let mut ready_sim = false;
    let mut ready_agents = vec![false; n];
    let since = Instant::now();
    while !(ready_sim && ready_agents.iter().all(|&r| r)) {
        truth_sub.drain(|s| ready_sim |= s.header().tick == READY_TICK)?;
        for (v, sub) in ctrl_subs.iter().enumerate() {
            sub.drain(|s| ready_agents[v] |= s.header().tick == READY_TICK)?;
        }
        if ready_sim && ready_agents.iter().all(|&r| r) {
            break;
        }
        if let Some(e) = child_failed(&mut children, &dir) {
            return Err(e);
        }
        if since.elapsed() > Duration::from_secs(60) {
            return Err(RunError::Setup(format!("processes did not come up within 60 s (simulator ready: {ready_sim}, agents: {ready_agents:?})")));
        }
        if waiter.wait(Duration::from_millis(100))? == WaitOutcome::Interrupted {
            return Err(RunError::Interrupted);
        }
    }
    to_sim_pub.publish(VehicleEndHeader { start: 1, ..VehicleEndHeader::default() }, &[])?;
    let mut channel = Channel::new(opts.channel.clone(), tick_s, opts.episode.seed ^ 0xc0ffee);
    let mut history: BTreeMap<u64, [TruthEntry; MAX_VEHICLES]> = BTreeMap::new();
    let mut schedule: Vec<Vec<(u64, PermitEntry)>> = vec![Vec::new(); n];
    let mut stats: Vec<StatsBuilder> = vec![StatsBuilder::default(); n];
    let mut counts: Vec<(u64, u64, u64)> = vec![(0, 0, 0); n];
    let mut dead = vec![false; n];
    let mut crashed = vec![false; n];
    let mut active = vec![true; n];
    let mut faults_done = vec![false; opts.faults.processes.len()];
    let mut last_tick = 0u64;
    let mut finished = false;
    while !finished {
        match waiter.wait(Duration::from_millis(200))? {
            WaitOutcome::Interrupted => return Err(RunError::Interrupted),
            WaitOutcome::TimedOut | WaitOutcome::Ready => {}
        }
        // Dead children: an agent that exits while its vehicle drives has crashed. One that
        // exits successfully has read its vehicle's end from the simulator, whose truth
        // saying so may simply not have been read here yet: not a crash.
        let mut ended = VehicleEndHeader::default();
        for (v, slot) in children.agents.iter_mut().enumerate() {
            let Some(c) = slot else { continue };
            if let Ok(Some(status)) = c.try_wait() {
                *slot = None;
                if status.success() {
                    dead[v] = true;
                } else if active[v] && !dead[v] {
                    tracing::warn!(vehicle = v, "agent exited while driving ({status})");
                    dead[v] = true;
                    crashed[v] = true;
                    ended.ended[ended.count as usize] = [v as u32, VehicleEnd::AgentCrashed as u32];
                    ended.count += 1;
                }
            }
        }
        if ended.count > 0 {
            to_sim_pub.publish(ended, &[])?;
        }
        // A simulator that has exited normally may have published truths (the last one
        // included) and the agents messages that are not read yet: read them all first, or
        // a loaded machine would end the run a tick early (seen as one message and one tick
        // fewer in deterministic results).
        let mut sim_exited = false;
        if let Some(c) = &mut children.sim {
            if let Ok(Some(status)) = c.try_wait() {
                children.sim = None;
                if !status.success() {
                    let log = std::fs::read_to_string(dir.join("sim.log")).unwrap_or_default();
                    return Err(RunError::Simulator(format!("{status}: {}", log.trim())));
                }
                sim_exited = true;
            }
        }
        let mut truths = Vec::new();
        truth_sub.drain(|s| {
            if s.header().tick != READY_TICK {
                truths.push(*s.header())
            }
        })?;
        for t in truths {
            last_tick = t.tick;
            history.insert(t.tick, t.entries);
            while history.len() > held + 4 {
                history.pop_first();
            }
            for v in 0..n {
                active[v] = t.entries[v].active == 1 && !dead[v];
            }
            // Process faults due by now.
            for (k, f) in opts.faults.processes.iter().enumerate() {
                if faults_done[k] || t.time_s < f.at_s {
                    continue;
                }
                faults_done[k] = true;
                if let Some(Some(c)) = children.agents.get(f.vehicle as usize) {
                    let sig = match f.kind {
                        ProcessFaultKind::Kill => libc::SIGKILL,
                        ProcessFaultKind::Hang => libc::SIGSTOP,
                    };
                    tracing::info!(vehicle = f.vehicle, ?f.kind, at_s = t.time_s, "injecting a process fault");
                    unsafe {
                        libc::kill(c.id() as i32, sig);
                    }
                }
            }
            // Messages sent during the previous tick: decide their fate per receiver.
            let mut msgs: Vec<MessageInfo> = Vec::new();
            for (sender, sub) in &v2v_subs {
                sub.drain(|s| {
                    let h = s.header();
                    if h.sender == *sender {
                        msgs.push(MessageInfo {
                            sender: h.sender,
                            seq: h.seq,
                            tick: h.tick,
                            bytes: s.len(),
                            // Measured on the wall clock: left out of deterministic results.
                            generation_s: if opts.deterministic { 0.0 } else { h.generation_ns as f64 * 1e-9 },
                            sender_pos: [h.pose[0], h.pose[1]],
                        });
                    }
                })?;
            }
            msgs.sort_by_key(|m| (m.tick, m.sender, m.seq));
            for m in &msgs {
                stats[m.sender as usize].sent(m.bytes);
                let tx = channel.transmit(m);
                let Some(at_send) = history.get(&m.tick) else { continue };
                for r in 0..n {
                    // Whether the receiver drove when the message was sent decides, not when
                    // this process noticed that a finished agent exited (a wall-clock race
                    // that made deterministic results differ by a delivery under load).
                    if r == m.sender as usize || crashed[r] || at_send[r].active == 0 {
                        continue;
                    }
                    let fate = channel.fate(m, tx, r as u32, [at_send[r].x, at_send[r].y]);
                    let latency_ms = (m.generation_s + if let Fate::Deliver { delay_s, .. } = &fate { *delay_s } else { 0.0 }) * 1e3;
                    stats[r].received(&fate, latency_ms);
                    if let Some(log) = v2v_log.as_mut() {
                        let (name, at_tick) = match &fate {
                            Fate::Deliver { at_tick, .. } => ("deliver", Some(*at_tick)),
                            Fate::OutOfRange => ("out_of_range", None),
                            Fate::Lost => ("lost", None),
                            Fate::Expired => ("expired", None),
                        };
                        let rec = laco_sim::record::V2vRecord { tick: m.tick, sender: m.sender, receiver: r as u32, seq: m.seq, bytes: m.bytes as u64, fate: name.into(), at_tick, latency_ms };
                        log.write(&rec)?;
                    }
                    let mut e = PermitEntry { sender: m.sender, seq: m.seq, kind: PermitKind::Discard as u32, ..PermitEntry::default() };
                    let at = match &fate {
                        Fate::Deliver { at_tick, delay_s, damage } => {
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
                            *at_tick
                        }
                        _ => t.tick,
                    };
                    schedule[r].push((at, e));
                }
            }
            // Permits of this tick for every driving vehicle (empty ones too: they release it).
            for r in 0..n {
                if !active[r] {
                    schedule[r].clear();
                    continue;
                }
                let mut p = PermitHeader { tick: t.tick, vehicle: r as u32, ..PermitHeader::default() };
                let mut later = Vec::new();
                for (at, e) in schedule[r].drain(..) {
                    if at <= t.tick && (p.count as usize) < MAX_PERMITS {
                        p.entries[p.count as usize] = e;
                        p.count += 1;
                    } else {
                        later.push((at, e));
                    }
                }
                schedule[r] = later;
                permit_pubs[r].publish(p, &[])?;
            }
            if t.done == 1 {
                finished = true;
            }
        }
        for (v, sub) in ctrl_subs.iter().enumerate() {
            sub.drain(|s| {
                let c = s.header();
                counts[v] = (c.accepted, c.rejected, c.missing);
            })?;
        }
        if sim_exited {
            break;
        }
    }
    // The simulator writes its results and exits; agents end with their routes.
    let deadline = Instant::now() + Duration::from_secs(30);
    while let Some(c) = &mut children.sim {
        match c.try_wait() {
            Ok(Some(status)) => {
                children.sim = None;
                if !status.success() {
                    let log = std::fs::read_to_string(dir.join("sim.log")).unwrap_or_default();
                    return Err(RunError::Simulator(format!("{status}: {}", log.trim())));
                }
            }
            _ if Instant::now() > deadline => return Err(RunError::Simulator("did not exit after the last tick".into())),
            _ => std::thread::sleep(Duration::from_millis(10)),
        }
    }
    for (v, sub) in ctrl_subs.iter().enumerate() {
        sub.drain(|s| {
            let c = s.header();
            counts[v] = (c.accepted, c.rejected, c.missing);
        })?;
    }
    children.kill_all();
    if let Some(log) = v2v_log {
        log.finish()?;
    }
    let text = std::fs::read_to_string(&session.results).map_err(|e| RunError::Io { what: format!("{}", session.results.display()), source: e })?;
    let result: RouteResult = serde_json::from_str(&text).map_err(|e| RunError::Simulator(format!("unreadable results: {e}")))?;
    let vehicles: Vec<VehicleRun> = result
        .vehicles
        .into_iter()
        .map(|r| {
            let v = r.id as usize;
            let mut s = stats.get(v).cloned().unwrap_or_default();
            let (_, rejected, missing) = counts.get(v).copied().unwrap_or_default();
            s.rejected_corrupt = rejected;
            s.lost += missing;
            s.delivered = s.delivered.saturating_sub(missing);
            VehicleRun { result: r, comm: s.finish() }
        })
        .collect();
    drop(_c);
    drop(_t);
    drop(waiter);
    drop((keep_obs, keep, keep_v2v, truth, to_sim, permit_pubs, v2v_subs, ctrl_subs, truth_sub, to_sim_pub));
    drop(node);
    guard.cleanup()?;
    let troubled = vehicles.iter().any(|v| matches!(v.result.termination, Termination::AgentCrashed | Termination::CommTimeout));
    if troubled {
        tracing::warn!(dir = %dir.display(), "a vehicle's agent crashed or timed out: its log is kept");
    } else if !opts.keep_work_dir {
        if let Err(e) = std::fs::remove_dir_all(&dir) {
            // The route is scored: a folder that cannot be removed is no reason to lose that.
            tracing::warn!(dir = %dir.display(), "could not remove the route's process folder: {e}");
        }
    }
    Ok(RouteRun {
        route: result.route,
        hidden_hazard: result.hidden_hazard,
        vehicles,
        scenarios: result.scenarios,
        run_id,
        wall_s: started.elapsed().as_secs_f64(),
        ticks: last_tick,
    })
}
