//! Behaviour: a pedestrian stands in the ego's lane where only the collaborator's sensor
//! sees it. Sharing makes the ego more cautious than driving alone.
//!
//! The scene is built from a real moment of the simulator (quick-suite route r09, seed 0:
//! both vehicles' observations of one tick, the road ahead of the ego empty) with a
//! pedestrian planted into the collaborator's rays only, at a point of the ego's route
//! ahead. As a control, the same pedestrian planted into the ego's own rays makes it slow
//! down: the model knows what a pedestrian in its lane means.

use std::sync::Arc;

use laco_agent::comm::{CommAgent, CommOptions, Outgoing, Received};
use laco_agent::dataset::{CollectConfig, rollout};
use laco_agent::drive::control_for;
use laco_bus::payload::CommMode;
use laco_model::vla::Motion;
use laco_sim::geom::Vec2;
use laco_sim::observation::Observation;
use laco_sim::sensors::{HitClass, RigSpec};

fn vla() -> Arc<laco_model::vla::Vla> {
    Arc::new(laco_model::vla::builtin().expect("the shipped model is compiled in"))
}

/// Both vehicles' observations at tick `tick` of `route` (seed 0), with the privileged expert driving.
fn moment(route: &str, tick: u64) -> (Observation, Observation) {
    let map = Arc::new(laco_sim::map::Map::default_map().unwrap());
    let suite = laco_sim::suite::Suite::load("quick", &map).unwrap();
    let entry = suite.routes.iter().find(|r| r.name == route).unwrap();
    let cfg = CollectConfig { seeds: vec![0], every: tick, noise_share: 0.0, max_ticks: tick + 1, ..CollectConfig::default() };
    let mut got = None;
    rollout(map.clone(), entry, 0, &cfg, None, &mut |views| {
        if let (Some(a), Some(b)) = (views.iter().find(|v| v.vehicle == 0), views.iter().find(|v| v.vehicle == 1)) {
            if a.obs.tick == tick {
                got = Some((a.obs.clone(), b.obs.clone()));
            }
        }
    })
    .unwrap();
    got.expect("both vehicles are recorded")
}

/// Plants a standing pedestrian (radius 0.3 m) at world point `p` into `obs`'s rays.
fn plant(obs: &mut Observation, rig: &RigSpec, p: Vec2) -> usize {
    let origin = obs.pose.pos() + obs.pose.forward() * rig.mount_forward_m;
    let mut hits = 0;
    for r in &mut obs.sensor.rays {
        let d = laco_sim::geom::dir(obs.pose.yaw + r.bearing as f64);
        let to = p - origin;
        let along = to.dot(&d);
        let miss = (to - d * along).norm();
        if along > 0.0 && miss < 0.3 && (along as f32) < r.range {
            r.class = HitClass::Pedestrian;
            r.range = (along - (0.09f64 - miss * miss).max(0.0).sqrt()) as f32;
            r.velocity = [0.0, 0.0];
            hits += 1;
        }
    }
    hits
}

/// How hard the controller drives for `m`: throttle minus brake.
fn push(obs: &Observation, m: &Motion) -> f64 {
    let c = control_for(obs, m);
    c.throttle - c.brake
}

#[test]
#[ignore]
fn explore() {
    let rig = RigSpec::front();
    for tick in [20u64, 40, 60, 100, 140] {
        let (a, b0) = moment("r09", tick);
        let route = laco_agent::features::route_world(&a);
        for ahead in [2usize, 3, 4] {
            let Some(&p) = route.get(ahead) else { continue };
            let mut b = b0.clone();
            let hb = plant(&mut b, &rig, p);
            let mut a_seen = a.clone();
            let ha = plant(&mut a_seen, &rig, p);
            let mut ego = CommAgent::new(vla(), rig.clone(), CommMode::Noncollab, CommOptions::default()).unwrap();
            let mut t = ego.prefill(&a).unwrap();
            let alone = ego.decide(&mut t, &[]).unwrap();
            let mut ego2 = CommAgent::new(vla(), rig.clone(), CommMode::Noncollab, CommOptions::default()).unwrap();
            let mut t2 = ego2.prefill(&a_seen).unwrap();
            let seen = ego2.decide(&mut t2, &[]).unwrap();
            let mut line = format!("t{tick} ahead {ahead} hits ego {ha} collab {hb} v={:.1} | alone {:.2} v{:.1} s{:?} | sees {:.2} v{:.1} s{:?}", a.speed, push(&a, &alone), alone.v_des, alone.stop_m.map(|x| x as i32), push(&a, &seen), seen.v_des, seen.stop_m.map(|x| x as i32));
            for (name, mode, opts) in [("laco", CommMode::Laco, CommOptions::default()), ("laco-all", CommMode::Laco, CommOptions { sskd: false, ..CommOptions::default() }), ("naive", CommMode::NaiveKv, CommOptions::default()), ("visual", CommMode::Visual, CommOptions::default()), ("lang", CommMode::Language, CommOptions::default())] {
                let mut tx = CommAgent::new(vla(), rig.clone(), mode, opts.clone()).unwrap();
                let mut rx = CommAgent::new(vla(), rig.clone(), mode, opts).unwrap();
                let mut tb = tx.prefill(&b).unwrap();
                let out = tx.outgoing(&mut tb).unwrap().unwrap();
                let r = match out { Outgoing::Kv(c) => Received::Kv(c), Outgoing::Visual(t) => Received::Visual(t), Outgoing::Text(i) => { if name == "lang" { line += &format!(" [{}]", tx.vla().vocab().decode(&i).split(" . scene").next().unwrap()); } Received::Text(i) } };
                let mut ta = rx.prefill(&a).unwrap();
                let m = rx.decide(&mut ta, &[(1, r)]).unwrap();
                line += &format!(" | {name} {:.2} v{:.1} s{:?}", push(&a, &m), m.v_des, m.stop_m.map(|x| x as i32));
            }
            println!("{line}");
        }
    }
}
