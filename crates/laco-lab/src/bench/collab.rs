//! `laco bench collab`: an open-loop check of collaboration, in minutes instead of a
//! closed-loop suite.
//!
//! **Moments.** The privileged expert drives a suite's routes (no perturbation); a moment
//! is a recorded tick at which a scenario's hazard (an actor scripted to cross a
//! vehicle's path) is within [`HAZARD_RANGE_M`] of a vehicle, one of its collaborators
//! detected it at the previous tick, and the vehicle's own sensor does not see it: what
//! only collaboration can tell.
//!
//! **Decisions.** At each moment the vehicle decides in every mode from its own
//! observation and what its collaborator sent at the previous tick (as the runtime
//! delivers it one tick later): `noncollab` (alone), `perception` (the collaborator's
//! detections merged into its object tokens, late fusion, with the memory of every tick's
//! merged detections an agent in that mode keeps), and the model's paradigms
//! (`language`, `visual`, `naive-kv`, `laco`) through [`CommAgent`], exactly as an agent
//! process does. Each decision is turned into pedals by the controller the agents use.
//!
//! **Labels.** The privileged expert's decision at that moment (the label), and the two
//! observable ones `laco train --sensor-labels` trains on: the sensor expert given the
//! collaborators' detections (the shared label) and on its own sensor alone. Where the
//! shared label brakes and the one alone does not, collaboration is what makes it brake.
//!
//! **Scores**, per mode, against the label and against the vehicle's decision alone:
//! * `brake_recall`: of the moments where the label brakes, the share where the mode
//!   brakes too; `shared_brake_recall` likewise against the shared label, and
//!   `collab_brake_recall` at the moments where the shared label brakes and the one alone
//!   does not (what collaboration adds);
//! * `false_brakes`: of the moments where the label does not brake, the share where the
//!   mode does;
//! * `pedal_error`: mean |(throttle − brake) − label's (throttle − brake)|;
//! * `caution`: mean (throttle − brake) of the mode minus that of the vehicle alone
//!   (negative: more cautious than alone).

use std::sync::Arc;

use laco_proto::CommMode;
use laco_model::ModelError;
use laco_model::vla::{Motion, Vla};
use laco_sim::actors::{ActorRef, ObjectState};
use laco_sim::episode::EpisodeError;
use laco_sim::map::Map;
use laco_sim::observation::Observation;
use laco_sim::sensors::RigSpec;
use laco_sim::suite::RouteEntry;
use serde::Serialize;

use laco_agent::comm::{CommAgent, Outgoing, Received};
use laco_proto::CommOptions;
use crate::dataset::{self, CollectConfig, motion_label};
use laco_agent::drive::control_for;
use laco_agent::features::{self, EgoMemory};
use laco_agent::text;

/// A hazard farther than this from the vehicle does not make a moment (the sensor
/// expert's own horizon for shared objects).
pub const HAZARD_RANGE_M: f64 = 80.0;

/// A brake command above this counts as braking.
const BRAKING: f64 = 0.05;

/// One moment where only a collaborator sees a hazard.
#[derive(Clone, Debug)]
pub struct Moment {
    pub route: String,
    pub seed: u64,
    pub vehicle: usize,
    pub obs: Observation,
    pub memory: EgoMemory,
    /// What the vehicle remembers with its collaborators' detections merged in every tick
    /// (a late-fusion receiver's memory, [`dataset::CollabTick::fused_memory`]).
    pub fused_memory: EgoMemory,
    /// The collaborator's observation and memory of the previous tick.
    pub sender: (usize, Observation, EgoMemory),
    /// The collaborators' detections of the previous tick.
    pub shared: Vec<ObjectState>,
    /// The hazard that makes the moment (the nearest one, where several do).
    pub hazard: ActorRef,
    /// The privileged expert's decision.
    pub label: Motion,
    /// The sensor expert's decisions given the collaborators' detections and alone.
    pub shared_label: Motion,
    pub alone_label: Motion,
}

/// Where the knowledge comes from at the ticks where only the collaborators' detections
/// make the sensor expert cautious (it slows for a walker at the kerb it knows of them and
/// would not alone): a moment needs the hazard in the previous tick's shared detections,
/// but the walker a collaborator saw may be one only remembered by then.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct CautionSources {
    /// Ticks where the sensor expert given the collaborators' detections is cautious and
    /// the one alone is not.
    pub ticks: usize,
    /// Of those, where the features find the kerb walker ([`features::kerb_walker`]) in what
    /// the vehicle remembers with the shared detections merged in.
    pub walker_known: usize,
    /// Of those, where that walker is in the previous tick's shared detections.
    pub walker_shared_now: usize,
    /// ... and in the nearest collaborator's object tokens of the previous tick, in
    /// `laco-world-v10` (its detections) and `laco-world-v11` (what it remembers too).
    pub walker_in_sender_tokens_v10: usize,
    pub walker_in_sender_tokens_v11: usize,
}

impl CautionSources {
    pub fn add(&mut self, other: &CautionSources) {
        self.ticks += other.ticks;
        self.walker_known += other.walker_known;
        self.walker_shared_now += other.walker_shared_now;
        self.walker_in_sender_tokens_v10 += other.walker_in_sender_tokens_v10;
        self.walker_in_sender_tokens_v11 += other.walker_in_sender_tokens_v11;
    }
}

/// The moments of one route driven with `seed`, and where the knowledge comes from at the
/// ticks only the shared detections make cautious.
pub fn moments(map: Arc<Map>, entry: &RouteEntry, seed: u64, rig: &RigSpec) -> Result<(Vec<Moment>, CautionSources), EpisodeError> {
    let cfg = CollectConfig { seeds: vec![seed], every: 1, noise_share: 0.0, rig: rig.clone(), collab: true, ..CollectConfig::default() };
    let mut out = Vec::new();
    let mut caution = CautionSources::default();
    dataset::rollout(map, entry, seed, &cfg, None, &mut |views| {
        for v in views {
            let Some(c) = &v.collab else { continue };
            if c.trace.cautious && !c.alone.cautious {
                caution.ticks += 1;
                if let Some(w) = features::kerb_walker(c.fused, c.fused_memory) {
                    caution.walker_known += 1;
                    caution.walker_shared_now += usize::from(c.shared.iter().any(|d| d.id == w.id));
                    if let Some((_, so, sm)) = c.sender {
                        caution.walker_in_sender_tokens_v10 += usize::from(features::Layout::V10.in_object_tokens(so, sm, w.id));
                        caution.walker_in_sender_tokens_v11 += usize::from(features::Layout::V11.in_object_tokens(so, sm, w.id));
                    }
                }
            }
            let Some((j, so, sm)) = c.sender else { continue };
            let ego = v.obs.pose.pos();
            let hidden = c
                .hazards
                .iter()
                .filter(|&&h| h != ActorRef::Cav(v.vehicle as u32) && !v.obs.sensor.detections.iter().any(|d| d.id == h))
                .filter_map(|&h| c.shared.iter().find(|d| d.id == h).map(|d| (h, (d.pos() - ego).norm())))
                .filter(|&(_, dist)| dist <= HAZARD_RANGE_M)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((hazard, _)) = hidden {
                out.push(Moment {
                    route: entry.name.clone(),
                    seed,
                    vehicle: v.vehicle,
                    obs: v.obs.clone(),
                    memory: v.memory.clone(),
                    fused_memory: c.fused_memory.clone(),
                    sender: (j, so.clone(), sm.clone()),
                    shared: c.shared.to_vec(),
                    hazard,
                    label: motion_label(&v.trace),
                    shared_label: motion_label(&c.trace),
                    alone_label: motion_label(&c.alone),
                });
            }
        }
    })?;
    Ok((out, caution))
}

/// One mode's scores over the moments (see the module docs).
#[derive(Clone, Debug, Serialize)]
pub struct ModeScore {
    pub mode: CommMode,
    pub moments: usize,
    pub brake_recall: f64,
    pub shared_brake_recall: f64,
    pub collab_brake_recall: f64,
    pub false_brakes: f64,
    pub pedal_error: f64,
    pub caution: f64,
}

/// `laco bench collab`'s result.
#[derive(Clone, Debug, Serialize)]
pub struct CollabBench {
    pub moments: usize,
    /// Moments where the label brakes, where the shared label does, and where the sensor
    /// expert alone does.
    pub label_brakes: usize,
    pub shared_label_brakes: usize,
    pub alone_label_brakes: usize,
    /// Moments where the shared label brakes and the one alone does not.
    pub collab_brakes: usize,
    /// Share of the moments where the hazard is among the object tokens the model reads:
    /// after the late-fusion merge at the receiver (`perception`), and in the sender's own
    /// frame (what a `visual`, naive-kv or LACO payload can carry of it as an object).
    pub hazard_in_merged_tokens: f64,
    pub hazard_in_sender_tokens: f64,
    pub modes: Vec<ModeScore>,
}

/// The modes compared, in table order.
pub const MODES: [CommMode; 6] = [CommMode::Noncollab, CommMode::Perception, CommMode::Language, CommMode::Visual, CommMode::NaiveKv, CommMode::Laco];

/// The receiver's observation with its collaborators' detections merged in (late fusion).
fn merged(m: &Moment) -> Observation {
    let mut obs = m.obs.clone();
    obs.sensor.detections = laco_agent::late_fusion::merge(&m.obs.sensor.detections, &m.shared, ActorRef::Cav(m.vehicle as u32), m.obs.pose.pos());
    obs
}

/// The vehicle's decision at `m` in `mode`.
fn decide(vla: &Arc<Vla>, rig: &RigSpec, mode: CommMode, opts: &CommOptions, m: &Moment) -> Result<Motion, ModelError> {
    let inst = |o: &Observation| vla.vocab().encode(text::instruction(o.command));
    if matches!(mode, CommMode::Noncollab | CommMode::Perception) {
        let agent = CommAgent::ego_only(vla.clone(), rig.clone());
        let (obs, memory) = if mode == CommMode::Perception { (merged(m), &m.fused_memory) } else { (m.obs.clone(), &m.memory) };
        let mut tick = agent.prefill_frame(&features::frame(agent.layout(), &obs, rig, memory), &inst(&obs))?;
        return agent.ego_decision(&mut tick);
    }
    let (j, so, sm) = &m.sender;
    let tx = CommAgent::new(vla.clone(), rig.clone(), mode, opts.clone())?;
    let mut tt = tx.prefill_frame(&features::frame(tx.layout(), so, rig, sm), &inst(so))?;
    let received = match tx.outgoing(&mut tt)? {
        Some(Outgoing::Kv(c)) => Received::Kv(c),
        Some(Outgoing::Visual(t)) => Received::Visual(t),
        Some(Outgoing::Text(ids)) => Received::Text(ids),
        None => return Err(ModelError::Input(format!("{mode} sends nothing"))),
    };
    let rx = CommAgent::new(vla.clone(), rig.clone(), mode, opts.clone())?;
    let mut tick = rx.prefill_frame(&features::frame(rx.layout(), &m.obs, rig, &m.memory), &inst(&m.obs))?;
    rx.decide(&mut tick, &[(*j as u32, received)])
}

/// Scores every mode of [`MODES`] on `moments` (LACO's knobs and the other modes' options
/// from `opts`).
pub fn bench_collab(vla: &Arc<Vla>, moments: &[Moment], rig: &RigSpec, opts: &CommOptions) -> Result<CollabBench, ModelError> {
    if moments.is_empty() {
        return Err(ModelError::Input("no moment where only a collaborator sees a hazard".into()));
    }
    // (throttle − brake, brakes) per moment: the label's, then each mode's.
    let pedals = |m: &Moment, motion: &Motion| {
        let c = control_for(&m.obs, motion);
        (c.throttle - c.brake, c.brake > BRAKING)
    };
    let labels: Vec<(f64, bool)> = moments.iter().map(|m| pedals(m, &m.label)).collect();
    let shared: Vec<bool> = moments.iter().map(|m| pedals(m, &m.shared_label).1).collect();
    let alone_label: Vec<bool> = moments.iter().map(|m| pedals(m, &m.alone_label).1).collect();
    // Braking that only the collaborators' detections call for.
    let by_collab: Vec<bool> = shared.iter().zip(&alone_label).map(|(s, a)| *s && !a).collect();
    let collab_brakes = by_collab.iter().filter(|&&b| b).count();
    let mut per_mode = Vec::with_capacity(MODES.len());
    for mode in MODES {
        let got = moments.iter().map(|m| decide(vla, rig, mode, opts, m).map(|d| pedals(m, &d))).collect::<Result<Vec<_>, _>>()?;
        per_mode.push(got);
    }
    let n = moments.len() as f64;
    let label_brakes = labels.iter().filter(|l| l.1).count();
    let shared_label_brakes = shared.iter().filter(|&&b| b).count();
    let alone = &per_mode[0];
    let modes = MODES
        .iter()
        .zip(&per_mode)
        .map(|(&mode, got)| {
            let both = got.iter().zip(&labels);
            let hits = both.clone().filter(|(g, l)| l.1 && g.1).count();
            let false_hits = both.clone().filter(|(g, l)| !l.1 && g.1).count();
            ModeScore {
                mode,
                moments: moments.len(),
                brake_recall: hits as f64 / label_brakes.max(1) as f64,
                shared_brake_recall: got.iter().zip(&shared).filter(|(g, s)| **s && g.1).count() as f64 / shared_label_brakes.max(1) as f64,
                collab_brake_recall: got.iter().zip(&by_collab).filter(|(g, c)| **c && g.1).count() as f64 / collab_brakes.max(1) as f64,
                false_brakes: false_hits as f64 / (moments.len() - label_brakes).max(1) as f64,
                pedal_error: both.map(|(g, l)| (g.0 - l.0).abs()).sum::<f64>() / n,
                caution: got.iter().zip(alone).map(|(g, a)| g.0 - a.0).sum::<f64>() / n,
            }
        })
        .collect();
    let share = |f: &dyn Fn(&Moment) -> bool| moments.iter().filter(|m| f(m)).count() as f64 / n;
    let layout = features::Layout::of(vla);
    Ok(CollabBench {
        moments: moments.len(),
        label_brakes,
        shared_label_brakes,
        alone_label_brakes: alone_label.iter().filter(|&&b| b).count(),
        collab_brakes,
        hazard_in_merged_tokens: share(&|m| layout.in_object_tokens(&merged(m), &m.fused_memory, m.hazard)),
        hazard_in_sender_tokens: share(&|m| layout.in_object_tokens(&m.sender.1, &m.sender.2, m.hazard)),
        modes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn r00_has_moments_only_the_collaborator_sees() {
        // Route r00 of the suite: a pedestrian behind a kiosk after a crossing, which the
        // oncoming collaborator sees.
        let map = Arc::new(Map::default_map().unwrap());
        let suite = laco_sim::suite::Suite::load("full", &map).unwrap();
        let entry = suite.routes.iter().find(|r| r.name == "r00").unwrap();
        let (ms, caution) = moments(map, entry, 0, &RigSpec::front()).unwrap();
        assert!(!ms.is_empty(), "r00 hides its walker from the vehicle it threatens");
        for m in &ms {
            assert!(m.sender.0 != m.vehicle && m.sender.1.tick + 1 == m.obs.tick, "the collaborator's view of the previous tick");
            assert!(m.shared.iter().any(|d| d.id == m.hazard), "the collaborators detected the hazard");
            assert!(!m.obs.sensor.detections.iter().any(|d| d.id == m.hazard), "the vehicle itself did not");
        }
        // The observable labels: told of the walker, the sensor expert is sometimes more
        // cautious than on its own sensor, and never less.
        let push = |m: &Moment, l: &Motion| {
            let c = control_for(&m.obs, l);
            c.throttle - c.brake
        };
        let more = ms.iter().filter(|m| push(m, &m.shared_label) < push(m, &m.alone_label) - 1e-6).count();
        let less = ms.iter().filter(|m| push(m, &m.shared_label) > push(m, &m.alone_label) + 1e-6).count();
        assert!(more > 0 && less == 0, "of {} moments, the shared label is more cautious at {more}, less at {less}", ms.len());
        // Every tick the shared detections make cautious has its kerb walker in the
        // vehicle's memory of them; by then the collaborator no longer sees it, so only
        // v11's tokens (what it remembers) can carry it.
        assert!(caution.ticks > 0 && caution.walker_known == caution.ticks, "{caution:?}");
        assert!(caution.walker_shared_now <= caution.walker_known && caution.walker_in_sender_tokens_v10 < caution.walker_in_sender_tokens_v11, "{caution:?}");
    }
}
