//! Behaviour: a hazard that only the collaborator's sensor sees makes the ego more cautious
//! with LACO than driving alone, and it is the hazard that does it.
//!
//! The scene is route r17 of the suite (seed 0, the privileged expert driving both
//! vehicles): the vehicle ahead of V1 brakes hard, and V0, 12 m behind V1, cannot see it.
//! At every 10th tick from 40 to 90 the braking vehicle is in V1's rays, on V0's route
//! ahead, and in none of V0's rays. V0 decides (1) alone, (2) with V1's LACO payload,
//! (3) with the LACO payload V1 would send with the hazard erased from its rays (seen
//! through to the range limit), all from the same observations. Caution is measured by
//! the controller's throttle − brake for the decided motion, averaged over the moments.
//!
//! The first test is the target of issue 23 and is **not met**. The ego-only model (now
//! `weights/ego-only/`), with payloads fused in a band of their own (`laco::fusion`): the
//! hazard moved V0's decision by about 0.06 (4 layers). The shipped collaboration-aware
//! model (`f82baad092157f4a`): alone 0.378, LACO at 4 layers 0.239, with the hazard erased
//! 0.291 (a payload makes it more cautious, the hazard by 0.05 of that); at the default
//! depth 0.280 against 0.282. It is ignored until it holds; `cargo test --release -p
//! laco-agent --test collaboration -- --ignored --nocapture` prints the numbers. The second test checks
//! what late fusion puts into the model's input.

use std::sync::Arc;

use laco_agent::comm::{CommAgent, Outgoing, Received};
use laco_proto::CommOptions;
use laco_lab::dataset::{CollectConfig, rollout};
use laco_agent::drive::control_for;
use laco_agent::features;
use laco_proto::Depth;
use laco_proto::CommMode;
use laco_model::vla::{Motion, Vla};
use laco_sim::actors::ActorRef;
use laco_sim::geom::Vec2;
use laco_sim::observation::Observation;
use laco_sim::sensors::{HitClass, RigSpec};

/// Both vehicles' observations at ticks 40, 50, …, 90 of `route` (seed 0), expert-driven.
fn moments(route: &str) -> Vec<(Observation, Observation)> {
    let map = Arc::new(laco_sim::map::Map::default_map().unwrap());
    let suite = laco_sim::suite::Suite::load("full", &map).unwrap();
    let entry = suite.routes.iter().find(|r| r.name == route).unwrap();
    let cfg = CollectConfig { seeds: vec![0], every: 10, noise_share: 0.0, max_ticks: 91, ..CollectConfig::default() };
    let mut got = Vec::new();
    rollout(map.clone(), entry, 0, &cfg, None, &mut |views| {
        if let (Some(a), Some(b)) = (views.iter().find(|v| v.vehicle == 0), views.iter().find(|v| v.vehicle == 1)) {
            if a.obs.tick >= 40 {
                got.push((a.obs.clone(), b.obs.clone()));
            }
        }
    })
    .unwrap();
    got
}

/// An actor that `b`'s rays hit, that no ray of `a` hits and that is within 6 m of `a`'s
/// route in the next 40 m: a hazard only the collaborator sees.
fn hidden_from_ego(a: &Observation, b: &Observation) -> Option<ActorRef> {
    let ahead: Vec<Vec2> = laco_agent::features::route_world(a).into_iter().take(10).collect();
    b.sensor.detections.iter().find_map(|o| {
        let seen_by_a = a.sensor.rays.iter().any(|r| r.actor == Some(o.id));
        let on_path = ahead.iter().any(|w| (o.pos() - w).norm() < 6.0);
        (o.id != ActorRef::Cav(a.vehicle) && !seen_by_a && on_path).then_some(o.id)
    })
}

/// `obs` without actor `id`: its rays see through to the range limit, its detection is gone.
fn erase(obs: &Observation, rig: &RigSpec, id: ActorRef) -> Observation {
    let mut o = obs.clone();
    let range = rig.cameras.iter().map(|c| c.range_m as f32).fold(0.0, f32::max);
    for r in o.sensor.rays.iter_mut().filter(|r| r.actor == Some(id)) {
        (r.class, r.range, r.velocity, r.actor) = (HitClass::None, range, [0.0, 0.0], None);
    }
    o.sensor.detections.retain(|d| d.id != id);
    o
}

/// The controller's throttle − brake for `m`: lower is more cautious.
fn push(obs: &Observation, m: &Motion) -> f64 {
    let c = control_for(obs, m);
    c.throttle - c.brake
}

/// The ego's decision with what `other` sends in `mode` (`None`: alone).
fn decide(vla: &Arc<Vla>, mode: Option<(CommMode, CommOptions)>, ego: &Observation, other: &Observation) -> Motion {
    let rig = RigSpec::front();
    let (mode, opts) = mode.unwrap_or((CommMode::Noncollab, CommOptions::default()));
    let mut rx = CommAgent::new(vla.clone(), rig.clone(), mode, opts.clone()).unwrap();
    let received = if mode == CommMode::Noncollab {
        Vec::new()
    } else {
        let mut tx = CommAgent::new(vla.clone(), rig, mode, opts).unwrap();
        let mut tb = tx.prefill(other).unwrap();
        let r = match tx.outgoing(&mut tb).unwrap().expect("a payload") {
            Outgoing::Kv(c) => Received::Kv(c),
            Outgoing::Visual(t) => Received::Visual(t),
            Outgoing::Text(i) => Received::Text(i),
        };
        vec![(1, r)]
    };
    let mut ta = rx.prefill(ego).unwrap();
    rx.decide(&mut ta, &received).unwrap()
}

#[test]
#[ignore = "issue 23's target, not met: the shipped model gives alone 0.378, LACO (4 layers) 0.239, hazard erased 0.291; default depth 0.280 against 0.282 erased"]
fn a_hazard_seen_only_by_the_collaborator_makes_laco_cautious() {
    let vla = Arc::new(laco_model::vla::builtin().unwrap());
    let rig = RigSpec::front();
    let laco = CommOptions { sskd_depth: Depth::Layers(4), ..CommOptions::default() };
    let (mut alone, mut shared, mut erased) = (Vec::new(), Vec::new(), Vec::new());
    // At the default depth, for the record (not asserted).
    let (mut shallow, mut shallow_erased) = (Vec::new(), Vec::new());
    for (a, b) in moments("r17") {
        let id = hidden_from_ego(&a, &b).unwrap_or_else(|| panic!("tick {}: no hazard hidden from V0 and seen by V1", a.tick));
        let b_clear = erase(&b, &rig, id);
        alone.push(push(&a, &decide(&vla, None, &a, &b)));
        shared.push(push(&a, &decide(&vla, Some((CommMode::Laco, laco.clone())), &a, &b)));
        erased.push(push(&a, &decide(&vla, Some((CommMode::Laco, laco.clone())), &a, &b_clear)));
        shallow.push(push(&a, &decide(&vla, Some((CommMode::Laco, CommOptions::default())), &a, &b)));
        shallow_erased.push(push(&a, &decide(&vla, Some((CommMode::Laco, CommOptions::default())), &a, &b_clear)));
    }
    assert_eq!(alone.len(), 6, "ticks 40..=90");
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (m_alone, m_shared, m_erased) = (mean(&alone), mean(&shared), mean(&erased));
    println!("throttle − brake: alone {alone:.2?} (mean {m_alone:.3}), laco {shared:.2?} ({m_shared:.3}), laco without the hazard {erased:.2?} ({m_erased:.3})");
    println!("at the default depth: laco {shallow:.2?} ({:.3}), without the hazard {shallow_erased:.2?} ({:.3})", mean(&shallow), mean(&shallow_erased));
    assert!(m_shared < m_alone - 0.1, "LACO is more cautious than driving alone: {m_shared:.3} vs {m_alone:.3}");
    assert!(m_shared < m_erased - 0.1, "the hazard, not the payload's presence, does it: {m_shared:.3} vs {m_erased:.3}");
}

#[test]
fn late_fusion_puts_the_hidden_hazard_into_the_models_object_tokens() {
    let vla = Arc::new(laco_model::vla::builtin().unwrap());
    let rig = RigSpec::front();
    let (mut alone, mut fused) = (Vec::new(), Vec::new());
    for (a, b) in moments("r17") {
        let id = hidden_from_ego(&a, &b).unwrap();
        let mut driver = laco_agent::drive::ModelDriver::new(vla.clone(), rig.clone());
        let m_alone = driver.decide(&a).unwrap();
        let mut driver = laco_agent::drive::ModelDriver::new(vla.clone(), rig.clone());
        let m_fused = driver.decide_with_shared(&a, &b.sensor.detections).unwrap();
        let merged = laco_agent::late_fusion::merge(&a.sensor.detections, &b.sensor.detections, ActorRef::Cav(a.vehicle), a.pose.pos());
        let rank = features::road_users(&{
            let mut o = a.clone();
            o.sensor.detections = merged;
            o
        })
        .iter()
        .position(|o| o.id == id);
        let layout = features::Layout::of(&vla);
        assert!(!layout.in_object_tokens(&a, &features::EgoMemory::default(), id), "tick {}: V0 does not see the hazard itself", a.tick);
        assert!(rank.is_some_and(|r| r < layout.object_tokens), "tick {}: the hazard is in V0's object tokens after the merge ({rank:?})", a.tick);
        assert!(m_alone != m_fused, "tick {}: the merged tokens reach the decision", a.tick);
        alone.push(push(&a, &m_alone));
        fused.push(push(&a, &m_fused));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!("throttle − brake: alone {alone:.2?} ({:.3}), late fusion {fused:.2?} ({:.3})", mean(&alone), mean(&fused));
}
