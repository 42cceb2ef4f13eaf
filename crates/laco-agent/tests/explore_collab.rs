use std::sync::Arc;
use laco_agent::comm::{CommAgent, CommOptions, Received};
use laco_agent::dataset::{CollectConfig, rollout};
use laco_bus::payload::CommMode;
use laco_sim::sensors::RigSpec;

#[test]
#[ignore]
fn explore() {
    let map = Arc::new(laco_sim::map::Map::default_map().unwrap());
    let suite = laco_sim::suite::Suite::load("quick", &map).unwrap();
    let vla = Arc::new(laco_model::vla::builtin().unwrap());
    let modes = [CommMode::Laco, CommMode::Laco, CommMode::NaiveKv, CommMode::Visual, CommMode::Language];
    let cfg = CollectConfig { seeds: vec![0], every: 2, noise_share: 0.0, ..CollectConfig::default() };
    for entry in suite.routes.iter().filter(|r| r.hidden_hazard()) {
        let mut ego = CommAgent::new(vla.clone(), RigSpec::front(), CommMode::Noncollab, CommOptions::default()).unwrap();
        let mut agents: Vec<(CommAgent, CommAgent)> = modes.iter().enumerate().map(|(k, &m)| { let o = if k == 1 { CommOptions { sskd: false, ..CommOptions::default() } } else { CommOptions::default() }; (CommAgent::new(vla.clone(), RigSpec::front(), m, o.clone()).unwrap(), CommAgent::new(vla.clone(), RigSpec::front(), m, o).unwrap()) }).collect();
        rollout(map.clone(), entry, 0, &cfg, None, &mut |views| {
            let (Some(a), Some(b)) = (views.iter().find(|v| v.vehicle == 0), views.iter().find(|v| v.vehicle == 1)) else { return };
            let route = laco_agent::features::route_world(a.obs);
            let hidden: Vec<_> = b.obs.sensor.detections.iter().filter(|o| o.class != laco_sim::actors::ActorClass::Vehicle && !a.obs.sensor.detections.iter().any(|x| x.id == o.id) && route.iter().take(8).any(|w| (o.pos() - w).norm() < 4.0)).collect();
            if hidden.is_empty() { return; }
            let mut t0 = ego.prefill(a.obs).unwrap();
            let base = ego.decide(&mut t0, &[]).unwrap();
            let mut line = format!("{} t{:4} v={:4.1} dets {}/{} expert `{}` stop={:?} | non v{:4.1} s{:?}", entry.name, a.obs.tick, a.obs.speed, a.obs.sensor.detections.len(), b.obs.sensor.detections.len(), a.reason, a.trace.stop_m.map(|x| x as i32), base.v_des, base.stop_m.map(|x| x as i32));
            for (k, (ra, rb)) in agents.iter_mut().enumerate() {
                let mut ta = ra.prefill(a.obs).unwrap();
                let mut tb = rb.prefill(b.obs).unwrap();
                let out = rb.outgoing(&mut tb).unwrap().unwrap();
                let recv = match out { laco_agent::comm::Outgoing::Kv(c) => Received::Kv(c), laco_agent::comm::Outgoing::Visual(t) => Received::Visual(t), laco_agent::comm::Outgoing::Text(i) => Received::Text(i) };
                let m = ra.decide(&mut ta, &[(1, recv)]).unwrap();
                line += &format!(" | {} v{:4.1} s{:?}", modes[k], m.v_des, m.stop_m.map(|x| x as i32));
            }
            println!("{line}");
        }).unwrap();
    }
}
