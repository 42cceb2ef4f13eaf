//! Training data for the driving model: rollouts of the privileged expert, recorded from
//! each connected vehicle's own point of view.
//!
//! The model sees only what the vehicle's own sensor shows ([`features::frame`]); the
//! labels are the privileged expert's decision ([`PlanTrace`]) and, for language, the
//! templated description of what that sensor shows ([`text::describe`]). The executed
//! controls are perturbed now and then (steering and speed excursions of 0.5–1.5 s, as in
//! DART), while the labels stay the expert's unperturbed decision, so the data shows how
//! to recover from states the expert alone would never reach. For the "driving with a text
//! context" task each sample also carries the other vehicle's description of the same tick.
//!
//! Routes: procedurally generated ones ([`random_routes`]) plus suite routes (the training
//! command keeps the quick suite's routes out).

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use laco_proto::CommMode;
use laco_model::vla::{CollabView, Motion, Sample, Vla, Vocab, special};
use laco_sim::actors::Control;
use laco_sim::driver::DriverInput;
use laco_sim::episode::{EpisodeConfig, EpisodeError, build_world, route_seed};
use laco_sim::expert::{DriverKind, Expert, PlanTrace};
use laco_sim::map::Map;
use laco_sim::sensors::RigSpec;
use laco_sim::suite::RouteEntry;
use laco_sim::world::Density;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use laco_agent::comm::{CommAgent, Outgoing, Received};
use laco_proto::CommOptions;
use laco_agent::drive::{ModelDriver, control_for};
use laco_agent::features::{self, EgoMemory, Layout};
use laco_agent::text;

/// How to collect.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectConfig {
    /// Seeds each route is driven with.
    pub seeds: Vec<u64>,
    /// Record every n-th tick of each vehicle.
    pub every: u64,
    /// Share of the time the executed control is perturbed.
    pub noise_share: f64,
    pub rig: RigSpec,
    pub vehicles: usize,
    pub density: Density,
    /// At most this many ticks per episode (0: the route's own timeout).
    pub max_ticks: u64,
    /// Also record what collaboration needs: the collaborators' detections and a
    /// collaborator's view of the previous tick, and the decision of a sensor expert given
    /// those detections (the label of what the vehicles observe together).
    #[serde(default)]
    pub collab: bool,
    /// The feature layout of the samples' frames (the model's to be trained; records
    /// written before layouts were named hold `laco-world-v3`).
    #[serde(default = "layout_v3")]
    pub layout: Layout,
    /// Share of the drive-offs (the ego stands, the expert accelerates) at which the
    /// executed control holds the ego still for 1–6 s more: the states of a model that
    /// keeps standing once it stood, labelled by the expert, who drives off ([`Stall`]).
    /// 0 (the default) draws nothing, so a collection is what it was without it.
    #[serde(default)]
    pub stall_share: f64,
    /// How the driving model drives a rollout that it drives (DAgger): `noncollab` (ego
    /// only) or `laco` (every vehicle sends its LACO payload each tick and fuses the
    /// others' of the tick before, as `laco run --comm laco` over a lossless channel). With
    /// several, each route and seed takes one of them by a hash of the two, so a round
    /// covers the states each mode reaches. Default: `noncollab`.
    #[serde(default = "ego_only")]
    pub dagger_comm: Vec<CommMode>,
}

fn layout_v3() -> Layout {
    Layout::V3
}

fn ego_only() -> Vec<CommMode> {
    vec![CommMode::Noncollab]
}

/// The modes a DAgger rollout can drive in ([`CollectConfig::dagger_comm`]).
pub const DAGGER_COMM: [CommMode; 2] = [CommMode::Noncollab, CommMode::Laco];

/// The driving model in `laco` mode on every vehicle of a rollout: what each sends at one
/// tick reaches the others at the next, as `laco run` delivers it over a lossless channel
/// (the f32 payload decodes to the cache that was sent, so it is handed over as it is).
struct LacoFleet {
    agents: Vec<CommAgent>,
    /// What each vehicle sent last tick.
    sent: Vec<Option<laco_model::KvCache>>,
}

impl LacoFleet {
    fn new(vla: &Arc<Vla>, rig: &RigSpec, n: usize) -> Result<LacoFleet, laco_model::ModelError> {
        let agents = (0..n).map(|_| CommAgent::new(vla.clone(), rig.clone(), CommMode::Laco, CommOptions::default())).collect::<Result<_, _>>()?;
        Ok(LacoFleet { agents, sent: vec![None; n] })
    }

    /// This tick's decision of every active vehicle (`None` for the others), fusing what the
    /// other active vehicles sent last tick; then what each sends now.
    fn decide(&mut self, obs: &[laco_sim::observation::Observation], active: &[bool]) -> Result<Vec<Option<Motion>>, laco_model::ModelError> {
        let n = self.agents.len();
        let mut sent = vec![None; n];
        let mut decided = vec![None; n];
        for i in (0..n).filter(|&i| active[i]) {
            let received: Vec<(u32, Received)> = (0..n)
                .filter(|&j| j != i && active[j])
                .filter_map(|j| self.sent[j].clone().map(|kv| (obs[j].vehicle as u32, Received::Kv(kv))))
                .collect();
            let mut tick = self.agents[i].prefill(&obs[i])?;
            decided[i] = Some(self.agents[i].decide(&mut tick, &received)?);
            if let Some(Outgoing::Kv(kv)) = self.agents[i].outgoing(&mut tick)? {
                sent[i] = Some(kv);
            }
        }
        self.sent = sent;
        Ok(decided)
    }
}

impl Default for CollectConfig {
    fn default() -> Self {
        Self {
            seeds: vec![1000],
            every: 2,
            noise_share: 0.25,
            rig: RigSpec::front(),
            vehicles: 2,
            density: Density::default(),
            max_ticks: 0,
            collab: false,
            layout: Layout::TRAIN,
            stall_share: 0.0,
            dagger_comm: ego_only(),
        }
    }
}

/// The motion label of an expert decision.
pub fn motion_label(t: &PlanTrace) -> Motion {
    Motion {
        v_des: t.v_des as f32,
        stop_m: t.stop_m.map(|m| m.max(0.0) as f32),
        lead_mps: t.lead_mps as f32,
        shift_m: t.shift_m as f32,
        acc: t.acc.clamp(-8.0, 4.0) as f32,
    }
}

/// A perturbation of the executed control (DART-style), per vehicle.
#[derive(Clone, Copy, Debug, Default)]
struct Perturbation {
    until: f64,
    steer: f64,
    /// Positive: extra throttle; negative: brake.
    pedal: f64,
}

impl Perturbation {
    fn apply(&mut self, rng: &mut ChaCha8Rng, t: f64, share: f64, trace: &PlanTrace, c: Control) -> Control {
        if t >= self.until && share > 0.0 {
            // Start one with a rate that gives `share` of the time perturbed (mean length 1 s).
            if rng.random::<f64>() < 0.1 * share / (1.0 - share).max(0.05) {
                let len = rng.random_range(0.5..1.5);
                self.until = t + len;
                self.steer = if rng.random::<bool>() { rng.random_range(-0.25..0.25) } else { 0.0 };
                self.pedal = match rng.random_range(0..3) {
                    0 => rng.random_range(0.2..0.6),
                    1 => -rng.random_range(0.2..0.6),
                    _ => 0.0,
                };
            } else {
                self.steer = 0.0;
                self.pedal = 0.0;
            }
        }
        if t >= self.until {
            return c;
        }
        let mut c = c;
        c.steer = (c.steer + self.steer).clamp(-1.0, 1.0);
        // Never push on towards something close.
        let close = trace.stop_m.is_some_and(|m| m < 15.0);
        if self.pedal > 0.0 && !close {
            c.throttle = (c.throttle + self.pedal).min(1.0);
            c.brake = 0.0;
        } else if self.pedal < 0.0 {
            c.throttle = 0.0;
            c.brake = c.brake.max(-self.pedal);
        }
        c
    }
}

/// Holding the ego still where the expert drives off, per vehicle ([`CollectConfig::stall_share`]).
#[derive(Clone, Copy, Debug, Default)]
struct Stall {
    /// Held until this time.
    until: f64,
    /// This standstill's drive-off has been drawn for (cleared once the ego moves).
    drawn: bool,
}

/// Below this speed (m/s) the ego stands (for [`drives_off`]).
const STALL_STILL_MPS: f64 = 0.1;
/// The expert drives off where it accelerates by more than this, m/s².
const DRIVE_OFF_MPS2: f64 = 0.5;

/// Whether the ego stands (at `speed`, m/s) where the expert, accelerating at `expert_acc`
/// m/s², drives off: what [`Stall`] holds, and what `examples/trace` counts.
pub fn drives_off(speed: f64, expert_acc: f64) -> bool {
    speed < STALL_STILL_MPS && expert_acc > DRIVE_OFF_MPS2
}

impl Stall {
    fn apply(&mut self, rng: &mut ChaCha8Rng, t: f64, share: f64, speed: f64, trace: &PlanTrace, c: Control) -> Control {
        if share <= 0.0 {
            return c;
        }
        let held = Control { throttle: 0.0, brake: c.brake.max(0.6), ..c };
        if t < self.until {
            return held;
        }
        if speed > 0.5 {
            self.drawn = false;
        }
        if !self.drawn && drives_off(speed, trace.acc) {
            self.drawn = true;
            if rng.random::<f64>() < share {
                self.until = t + rng.random_range(1.0..6.0);
                return held;
            }
        }
        c
    }
}

/// The context text of vehicle `j` as vehicle `i`'s prompt sees it: `<agent> j : words…`.
pub fn context_ids(vocab: &Vocab, sender: u32, description: &str) -> Vec<u32> {
    let mut ids = vec![special::AGENT, vocab.id(&sender.to_string()).unwrap_or(special::UNK), vocab.id(":").unwrap_or(special::UNK)];
    ids.extend(vocab.encode(description));
    ids
}

/// What a rollout shows its recorder for one vehicle at one recorded tick.
pub struct TickView<'a> {
    pub vehicle: usize,
    pub obs: &'a laco_sim::observation::Observation,
    pub memory: &'a EgoMemory,
    pub trace: PlanTrace,
    /// The expert's reason for its decision.
    pub reason: &'static str,
    /// With [`CollectConfig::collab`]: what the collaborators share with this vehicle.
    pub collab: Option<CollabTick<'a>>,
}

/// What the collaborators of one vehicle share at one recorded tick (their messages of the
/// previous tick, as the runtime delivers them one tick later).
pub struct CollabTick<'a> {
    /// Every active collaborator's detections of the previous tick.
    pub shared: &'a [laco_sim::actors::ObjectState],
    /// The decision of the sensor expert that drives on this vehicle's sensor plus
    /// `shared` (it runs beside the privileged expert every tick, without driving).
    pub trace: PlanTrace,
    /// The decision of a sensor expert on this vehicle's sensor alone (likewise): where
    /// the two differ, collaboration changes what to do.
    pub alone: PlanTrace,
    /// What this vehicle remembers with the collaborators' detections merged in every
    /// tick, as a late-fusion receiver's agent keeps it (the features' lead and kerb
    /// walker of [`Sample::shared_frame`] come from it, as the sensor expert given those
    /// detections remembers them too).
    pub fused_memory: &'a EgoMemory,
    /// This vehicle's observation with `shared` merged into its detections (late fusion).
    pub fused: &'a laco_sim::observation::Observation,
    /// The nearest active collaborator's observation and memory of the previous tick.
    pub sender: Option<(usize, &'a laco_sim::observation::Observation, &'a EgoMemory)>,
    /// The scenarios' hazards at this tick (ground truth: actors scripted to cross a
    /// vehicle's path; for benchmarks, never for the model).
    pub hazards: &'a [laco_sim::actors::ActorRef],
}

/// Drives one route and shows `record` every active vehicle every `cfg.every` ticks (all
/// vehicles of a tick before the world steps). The privileged expert decides every tick
/// (its decision is the label); what is executed is its control perturbed by
/// `cfg.noise_share`, or, with `policy`, the driving model's control (DAgger: the states
/// the model itself reaches, labelled by the expert).
pub fn rollout(
    map: Arc<Map>,
    entry: &RouteEntry,
    seed: u64,
    cfg: &CollectConfig,
    policy: Option<&Arc<Vla>>,
    record: &mut dyn FnMut(&[TickView]),
) -> Result<(), EpisodeError> {
    let ecfg = EpisodeConfig { driver: DriverKind::Privileged, rig: cfg.rig.clone(), vehicles: cfg.vehicles, seed, density: cfg.density, ..EpisodeConfig::default() };
    let mut world = build_world(map, entry, &ecfg)?;
    let map = world.map.clone();
    let n = world.cavs.len();
    let mut experts: Vec<Expert> = (0..n).map(|_| Expert::new(DriverKind::Privileged)).collect();
    let mut memories = vec![EgoMemory::default(); n];
    let mut noise = vec![Perturbation::default(); n];
    let mut stalls = vec![Stall::default(); n];
    let mut rng = ChaCha8Rng::seed_from_u64(route_seed(seed, &entry.name) ^ 0xDA7A);
    let timeout = world.cavs.iter().map(|c| c.criteria.route_timeout_s()).fold(0.0, f64::max) / ecfg.timing.tick_s() + 10.0;
    let max_ticks = if cfg.max_ticks > 0 { (cfg.max_ticks as f64).min(timeout) } else { timeout };
    let mut controls = vec![Control::STOP; n];
    // The model drives (DAgger) ego-only or, with `laco` drawn for this route and seed,
    // every vehicle in LACO mode.
    let modes = if cfg.dagger_comm.is_empty() { ego_only() } else { cfg.dagger_comm.clone() };
    let mode = modes[(route_seed(seed, &entry.name) % modes.len() as u64) as usize];
    let mut fleet = match (policy, mode) {
        (Some(vla), CommMode::Laco) => Some(LacoFleet::new(vla, &cfg.rig, n).map_err(|e| EpisodeError::Setup { route: entry.name.clone(), message: format!("the model cannot drive in laco mode: {e}") })?),
        _ => None,
    };
    let mut models: Vec<ModelDriver> = policy.filter(|_| fleet.is_none()).map(|vla| (0..n).map(|_| ModelDriver::new(vla.clone(), cfg.rig.clone())).collect()).unwrap_or_default();
    // Collaboration: a sensor expert per vehicle that sees the collaborators' detections,
    // and every vehicle's observation and memory of the previous tick.
    let mut shared_experts: Vec<Expert> = if cfg.collab { (0..n).map(|_| Expert::new(DriverKind::Sensor)).collect() } else { Vec::new() };
    let mut alone_experts: Vec<Expert> = if cfg.collab { (0..n).map(|_| Expert::new(DriverKind::Sensor)).collect() } else { Vec::new() };
    let mut previous: Vec<Option<(laco_sim::observation::Observation, EgoMemory)>> = vec![None; n];
    let mut fused_memories = vec![EgoMemory::default(); if cfg.collab { n } else { 0 }];
    while !world.done() && (world.tick as f64) < max_ticks {
        let recording = world.tick % cfg.every.max(1) == 0;
        let obs: Vec<_> = (0..n).map(|i| world.observe(i, &cfg.rig)).collect();
        let mut shown: Vec<(usize, PlanTrace, &'static str, Option<(PlanTrace, PlanTrace)>)> = Vec::new();
        let shared_with: Vec<Vec<laco_sim::actors::ObjectState>> = (0..n)
            .filter(|_| cfg.collab)
            .map(|i| previous.iter().enumerate().filter(|&(j, p)| j != i && p.is_some() && world.cavs[j].active()).flat_map(|(_, p)| p.iter().flat_map(|(o, _)| o.sensor.detections.iter().copied())).collect())
            .collect();
        // A model error leaves the tick to the expert's control, as for the ego-only model.
        let active: Vec<bool> = (0..n).map(|i| world.cavs[i].active()).collect();
        let fused_obs: Vec<laco_sim::observation::Observation> = shared_with.iter().zip(&obs).map(|(shared, o)| fused_observation(o, shared)).collect();
        let fleet_decisions = fleet.as_mut().and_then(|f| f.decide(&obs, &active).ok());
        for i in 0..n {
            if !world.cavs[i].active() {
                controls[i] = Control::STOP;
                continue;
            }
            memories[i].update(&obs[i]);
            if let Some(fused) = fused_memories.get_mut(i) {
                fused.update(&fused_obs[i]);
            }
            let input = DriverInput { obs: &obs[i], map: &map, route: &world.cavs[i].route, truth: Some(world.objects()), shared: &[] };
            let c = experts[i].drive(&input);
            let trace = experts[i].trace;
            let shared_trace = shared_experts.get_mut(i).zip(alone_experts.get_mut(i)).map(|(e, a)| {
                e.drive(&DriverInput { obs: &obs[i], map: &map, route: &world.cavs[i].route, truth: None, shared: &shared_with[i] });
                a.drive(&DriverInput { obs: &obs[i], map: &map, route: &world.cavs[i].route, truth: None, shared: &[] });
                (e.trace, a.trace)
            });
            if recording {
                shown.push((i, trace, experts[i].reason, shared_trace));
            }
            let executed = match (&fleet_decisions, models.get_mut(i)) {
                (Some(d), _) => d[i].map_or(c, |motion| control_for(&obs[i], &motion)),
                (None, Some(m)) => m.decide(&obs[i]).map(|motion| control_for(&obs[i], &motion)).unwrap_or(c),
                (None, None) => c,
            };
            let perturbed = noise[i].apply(&mut rng, world.time, cfg.noise_share, &trace, executed);
            controls[i] = stalls[i].apply(&mut rng, world.time, cfg.stall_share, obs[i].speed, &trace, perturbed);
        }
        let hazards: Vec<laco_sim::actors::ActorRef> = if cfg.collab && !shown.is_empty() { world.objects().iter().filter(|o| o.threat.is_some()).map(|o| o.id).collect() } else { Vec::new() };
        if !shown.is_empty() {
            let views: Vec<TickView> = shown
                .iter()
                .map(|&(i, trace, reason, shared_trace)| {
                    let collab = shared_trace.map(|(trace, alone)| {
                        let sender = nearest_sender(i, &obs[i], &world, &previous);
                        CollabTick { shared: &shared_with[i], trace, alone, fused_memory: &fused_memories[i], fused: &fused_obs[i], sender, hazards: &hazards }
                    });
                    TickView { vehicle: i, obs: &obs[i], memory: &memories[i], trace, reason, collab }
                })
                .collect();
            record(&views);
        }
        if cfg.collab {
            for i in 0..n {
                previous[i] = world.cavs[i].active().then(|| (obs[i].clone(), memories[i].clone()));
            }
        }
        world.step(&controls);
    }
    Ok(())
}

/// The nearest other driving vehicle's observation and memory of the previous tick: the
/// collaborator whose payload vehicle `i`'s sample carries.
fn nearest_sender<'a>(
    i: usize,
    obs: &laco_sim::observation::Observation,
    world: &laco_sim::world::World,
    previous: &'a [Option<(laco_sim::observation::Observation, EgoMemory)>],
) -> Option<(usize, &'a laco_sim::observation::Observation, &'a EgoMemory)> {
    let me = obs.pose.pos();
    (0..previous.len())
        .filter(|&j| j != i && world.cavs[j].active())
        .filter_map(|j| previous[j].as_ref().map(|(o, m)| (j, o, m)))
        .min_by(|a, b| (a.1.pose.pos() - me).norm().total_cmp(&(b.1.pose.pos() - me).norm()))
}

/// `obs` with `shared` detections merged into its own (late fusion,
/// [`laco_agent::late_fusion::merge`]).
fn fused_observation(obs: &laco_sim::observation::Observation, shared: &[laco_sim::actors::ObjectState]) -> laco_sim::observation::Observation {
    let me = laco_sim::actors::ActorRef::Cav(obs.vehicle);
    let mut fused = obs.clone();
    fused.sensor.detections = laco_agent::late_fusion::merge(&obs.sensor.detections, shared, me, obs.pose.pos());
    fused
}

/// The ego's frame of `fused` (its observation with the shared detections merged in, late
/// fusion) when they change its object tokens; `memory` is what the vehicle remembers
/// with them merged in.
fn shared_frame(layout: Layout, obs: &laco_sim::observation::Observation, own: &EgoMemory, fused: &laco_sim::observation::Observation, rig: &RigSpec, memory: &EgoMemory) -> Option<laco_model::vla::Frame> {
    let tokens = |o: &laco_sim::observation::Observation, m: &EgoMemory| -> Vec<_> { layout.object_users(o, m).iter().map(|o| o.id).collect() };
    (tokens(obs, own) != tokens(fused, memory)).then(|| features::frame(layout, fused, rig, memory))
}

/// One episode's samples, or why it could not be driven.
type EpisodeSamples = Result<Vec<Sample>, EpisodeError>;

/// Drives one route with the privileged expert and records every vehicle's samples.
pub fn collect_episode(map: Arc<Map>, entry: &RouteEntry, seed: u64, cfg: &CollectConfig, vocab: &Vocab, policy: Option<&Arc<Vla>>) -> Result<Vec<Sample>, EpisodeError> {
    let mut out = Vec::new();
    rollout(map, entry, seed, cfg, policy, &mut |views| {
        let descs: Vec<String> = views.iter().map(|v| text::describe(cfg.layout, v.obs, v.memory, v.reason)).collect();
        for (k, v) in views.iter().enumerate() {
            if v.obs.sensor.rays.is_empty() {
                continue;
            }
            // The context: another vehicle's description of the same tick.
            let context = views
                .iter()
                .zip(&descs)
                .find(|(o, _)| o.vehicle != v.vehicle)
                .map(|(o, d)| context_ids(vocab, o.vehicle as u32, d))
                .unwrap_or_default();
            let frame = features::frame(cfg.layout, v.obs, &cfg.rig, v.memory);
            let mut sample = Sample {
                describe_marks: features::describe_marks(cfg.layout, &frame),
                frame,
                instruction: vocab.encode(text::instruction(v.obs.command)),
                context,
                description: vocab.encode(&descs[k]),
                motion: motion_label(&v.trace),
                ..Sample::default()
            };
            sample.caution.privileged = v.trace.cautious;
            if let Some(c) = &v.collab {
                sample.shared_motion = Some(motion_label(&c.trace));
                sample.alone_motion = Some(motion_label(&c.alone));
                sample.caution.shared = c.trace.cautious;
                sample.caution.alone = c.alone.cautious;
                sample.shared_frame = shared_frame(cfg.layout, v.obs, v.memory, c.fused, &cfg.rig, c.fused_memory);
                sample.collab = c.sender.map(|(j, o, m)| CollabView { sender: j as u32, frame: features::frame(cfg.layout, o, &cfg.rig, m), instruction: vocab.encode(text::instruction(o.command)) });
            }
            out.push(sample);
        }
    })?;
    Ok(out)
}

/// Collects every (route, seed) pair on up to `jobs` threads, in a fixed order (the result
/// does not depend on `jobs`). Routes that cannot be built are skipped and named in the
/// returned list of problems.
pub fn collect(
    map: Arc<Map>,
    routes: &[RouteEntry],
    cfg: &CollectConfig,
    vocab: &Vocab,
    policy: Option<&Arc<Vla>>,
    jobs: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> (Vec<Sample>, Vec<String>) {
    let work: Vec<(usize, u64)> = (0..routes.len()).flat_map(|r| cfg.seeds.iter().map(move |&s| (r, s))).collect();
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<EpisodeSamples>>> = work.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..jobs.clamp(1, work.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    if k >= work.len() {
                        break;
                    }
                    let (r, seed) = work[k];
                    let res = collect_episode(map.clone(), &routes[r], seed, cfg, vocab, policy);
                    if let Ok(mut slot) = slots[k].lock() {
                        *slot = Some(res);
                    }
                    progress(done.fetch_add(1, Ordering::SeqCst) + 1, work.len());
                }
            });
        }
    });
    let mut samples = Vec::new();
    let mut problems = Vec::new();
    for (k, slot) in slots.into_iter().enumerate() {
        match slot.into_inner().ok().flatten() {
            Some(Ok(s)) => samples.extend(s),
            Some(Err(e)) => problems.push(format!("seed {}: {e}", work[k].1)),
            None => problems.push(format!("route {} seed {}: not run", routes[work[k].0].name, work[k].1)),
        }
    }
    (samples, problems)
}

/// `n` procedurally generated training routes (start, turns, layout and scenarios drawn
/// from `seed`); only routes the map accepts are returned, named `gen<k>`.
pub fn random_routes(map: &Map, n: usize, seed: u64) -> Vec<RouteEntry> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n);
    let mut tries = 0;
    while out.len() < n && tries < 50 * n.max(1) {
        tries += 1;
        let name = format!("gen{}", out.len());
        let turns: Vec<&str> = (0..rng.random_range(1..=2)).map(|_| ["straight", "straight", "left", "right"][rng.random_range(0..4)]).collect();
        let distance = rng.random_range(40.0..75.0f64).round();
        let layout = ["same_lane_ahead", "oncoming", "cross_street", "cross_street_right"][rng.random_range(0..4)];
        let mut scenarios = Vec::new();
        let kinds = rng.random_range(0..=2);
        for _ in 0..kinds {
            let vehicle = if rng.random::<f64>() < 0.3 { 1 } else { 0 };
            let side = if rng.random::<bool>() { "left" } else { "right" };
            let s = match rng.random_range(0..6) {
                0 => serde_json::json!({"kind": "pedestrian_emerge", "vehicle": vehicle, "at_m": (distance + rng.random_range(30.0..55.0f64)).round(), "side": side}),
                1 => serde_json::json!({"kind": "cyclist_emerge", "vehicle": vehicle, "at_m": (distance + rng.random_range(30.0..55.0f64)).round(), "side": side}),
                2 => serde_json::json!({"kind": "occluded_junction", "vehicle": vehicle, "from": side}),
                3 => serde_json::json!({"kind": "turning_vehicle", "vehicle": vehicle}),
                4 => serde_json::json!({"kind": "lead_brake", "vehicle": vehicle, "at_m": rng.random_range(15.0..35.0f64).round()}),
                _ => serde_json::json!({"kind": "obstacle_in_lane", "vehicle": vehicle, "at_m": rng.random_range(18.0..(distance - 15.0).max(19.0)).round()}),
            };
            scenarios.push(s);
        }
        let arm = ["north", "east", "south", "west"][rng.random_range(0..4)];
        let junction = [rng.random_range(0..4), rng.random_range(0..4)];
        let lane = rng.random_range(0..2);
        let entry = serde_json::json!({
            "name": name,
            "start": {"junction": junction, "arm": arm, "lane": lane, "distance_m": distance},
            "turns": turns,
            "end_m": rng.random_range(30.0..60.0f64).round(),
            "layout": layout,
            "scenario": scenarios,
        });
        if let Some(entry) = accepted(map, entry, seed) {
            out.push(entry);
        }
    }
    out
}

/// `n` generated routes that each put a broken-down vehicle in the lane of one of the two
/// vehicles, where the expert can pass it before the next junction: lane changes to pass
/// are rare in [`random_routes`] (about 0.6 % of its samples shift the path by more than
/// 0.5 m), so the model learns to stop behind a standing vehicle rather than to pass it.
/// Kerb-lane starts (passed on the left) and inner-lane starts (passed on the right)
/// alternate; names are `ovt0`, `ovt1`, ...
pub fn overtake_routes(map: &Map, n: usize, seed: u64) -> Vec<RouteEntry> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6f76_7274_616b_6521);
    let mut out = Vec::with_capacity(n);
    let mut tries = 0;
    while out.len() < n && tries < 50 * n.max(1) {
        tries += 1;
        let lane = 1 - out.len() % 2;
        let distance = rng.random_range(55.0..80.0f64).round();
        // Room to pass: the expert is back in lane about 25 m past the obstacle.
        let at_m = rng.random_range(20.0..(distance - 27.0)).round();
        let turns: Vec<&str> = (0..rng.random_range(1..=2)).map(|_| ["straight", "straight", "left", "right"][rng.random_range(0..4)]).collect();
        let layout = ["same_lane_ahead", "oncoming", "cross_street", "cross_street_right"][rng.random_range(0..4)];
        let vehicle = if rng.random::<f64>() < 0.3 { 1 } else { 0 };
        let junction = [rng.random_range(0..4), rng.random_range(0..4)];
        let arm = ["north", "east", "south", "west"][rng.random_range(0..4)];
        let entry = serde_json::json!({
            "name": format!("ovt{}", out.len()),
            "start": {"junction": junction, "arm": arm, "lane": lane, "distance_m": distance},
            "turns": turns,
            "end_m": rng.random_range(30.0..60.0f64).round(),
            "layout": layout,
            "scenario": [{"kind": "obstacle_in_lane", "vehicle": vehicle, "at_m": at_m}],
        });
        if let Some(entry) = accepted(map, entry, seed) {
            out.push(entry);
        }
    }
    out
}

/// The route, if it parses and its world builds (route fits the map, scenarios fit the route).
fn accepted(map: &Map, entry: serde_json::Value, seed: u64) -> Option<RouteEntry> {
    let entry = serde_json::from_value::<RouteEntry>(entry).ok()?;
    let cfg = EpisodeConfig { driver: DriverKind::Privileged, vehicles: 2, seed, density: Density { vehicles: 0, pedestrians: 0, cyclists: 0, rule_breaker_share: 0.0 }, ..EpisodeConfig::default() };
    build_world(Arc::new(map.clone()), &entry, &cfg).is_ok().then_some(entry)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stall_holds_the_ego_where_the_expert_drives_off() {
        // Every route starts at rest, so each vehicle drives off at least once.
        let map = Arc::new(Map::default_map().unwrap());
        let suite = laco_sim::suite::Suite::load("smoke", &map).unwrap();
        let entry = &suite.routes[0];
        let standing = |stall_share: f64| {
            let cfg = CollectConfig { seeds: vec![0], every: 1, noise_share: 0.0, max_ticks: 120, stall_share, ..CollectConfig::default() };
            let mut n = 0;
            rollout(map.clone(), entry, 0, &cfg, None, &mut |views| {
                n += views.iter().filter(|v| drives_off(v.obs.speed, v.trace.acc)).count();
            })
            .unwrap();
            n
        };
        let (free, held) = (standing(0.0), standing(1.0));
        // Held at least 1 s (10 ticks) per vehicle, two vehicles.
        assert!(held >= free + 20, "standing ticks where the expert drives off: {free} without stalls, {held} with");
    }

    #[test]
    fn a_laco_dagger_rollout_drives_on_the_others_payloads() {
        // The built-in model drives the smoke route's two vehicles ego-only, then in LACO
        // mode: the payloads change its decisions, so the vehicles go elsewhere.
        let map = Arc::new(Map::default_map().unwrap());
        let suite = laco_sim::suite::Suite::load("smoke", &map).unwrap();
        let entry = &suite.routes[0];
        let vla = Arc::new(laco_model::vla::builtin().unwrap());
        let drive = |mode: CommMode| {
            let cfg = CollectConfig { seeds: vec![0], every: 1, noise_share: 0.0, max_ticks: 60, dagger_comm: vec![mode], ..CollectConfig::default() };
            let mut poses = Vec::new();
            rollout(map.clone(), entry, 0, &cfg, Some(&vla), &mut |views| poses.extend(views.iter().map(|v| (v.vehicle, v.obs.pose.pos())))).unwrap();
            poses
        };
        let (alone, laco) = (drive(CommMode::Noncollab), drive(CommMode::Laco));
        assert_eq!(alone.len(), laco.len(), "both drive every tick of both vehicles");
        let apart = alone.iter().zip(&laco).map(|(a, b)| (a.1 - b.1).norm()).fold(0.0, f64::max);
        assert!(apart > 0.01, "the LACO rollout went where the ego-only one did (at most {apart} m apart)");
    }

    #[test]
    fn a_walker_at_the_kerb_that_only_the_collaborator_sees_makes_the_shared_label_cautious() {
        // Route r03 of the suite: a pedestrian waits at the kerb behind a parked truck; the
        // oncoming collaborator sees it.
        let map = Arc::new(Map::default_map().unwrap());
        let suite = laco_sim::suite::Suite::load("full", &map).unwrap();
        let entry = suite.routes.iter().find(|r| r.name == "r03").unwrap();
        let vocab = Vocab::new(&text::vocabulary()).unwrap();
        let cfg = CollectConfig { seeds: vec![0], every: 2, noise_share: 0.0, collab: true, ..CollectConfig::default() };
        let samples = collect_episode(map, entry, 0, &cfg, &vocab, None).unwrap();
        let only_shared = samples.iter().filter(|s| s.caution.shared && !s.caution.alone).count();
        assert!(only_shared > 0, "of {} samples, none where the shared detections alone make the sensor expert cautious", samples.len());
        // A cautious label has lowered its desired speed below cruise, and caution is not
        // the rule even on a route built around a walker at the kerb.
        for s in samples.iter().filter(|s| s.caution.shared) {
            let m = s.shared_motion.unwrap();
            assert!(m.v_des < 8.0 - laco_sim::expert::CAUTION_MPS as f32, "a cautious label at {} m/s", m.v_des);
        }
        let cautious = samples.iter().filter(|s| s.caution.shared || s.caution.alone || s.caution.privileged).count();
        assert!(cautious * 2 < samples.len(), "{cautious} of {} samples cautious", samples.len());
        // In laco-world-v10 the late-fusion frame's state token holds the walker the
        // shared label slows for (the collaborator's detections merged in and remembered),
        // the ego's own frame does not.
        let cfg = CollectConfig { layout: Layout::V10, ..cfg };
        let samples = collect_episode(Arc::new(Map::default_map().unwrap()), entry, 0, &cfg, &vocab, None).unwrap();
        let seen_at = Layout::V10.state_fields().iter().position(|&f| f == "kerb walker: seen").unwrap();
        let only_shared: Vec<&Sample> = samples.iter().filter(|s| s.caution.shared && !s.caution.alone).collect();
        let in_shared = only_shared.iter().filter(|s| s.shared_frame.as_ref().is_some_and(|f| f.state[seen_at] == 1.0)).count();
        let in_own = only_shared.iter().filter(|s| s.frame.state[seen_at] == 1.0).count();
        assert!(in_shared * 10 >= only_shared.len() * 9, "the shared frame holds the kerb walker at {in_shared} of {}", only_shared.len());
        assert_eq!(in_own, 0);
    }
}
