use std::sync::Arc;
use laco_agent::dataset::CollectConfig;
use laco_agent::eval;
use laco_sim::sensors::RigSpec;
#[test]
#[ignore]
fn explore_desc() {
    let map = Arc::new(laco_sim::map::Map::default_map().unwrap());
    let suite = laco_sim::suite::Suite::load("quick", &map).unwrap();
    let vla = laco_model::vla::builtin().unwrap();
    let cfg = CollectConfig { seeds: vec![7], every: 20, ..CollectConfig::default() };
    let mut shown = 0;
    for entry in &suite.routes {
        for s in eval::scenes(map.clone(), entry, 7, &cfg).unwrap() {
            if !s.template.contains("pedestrian") || shown > 25 { continue; }
            shown += 1;
            let g = eval::generate(&vla, &s, &RigSpec::front()).unwrap();
            let peds: Vec<String> = s.obs.sensor.detections.iter().filter(|o| o.class == laco_sim::actors::ActorClass::Pedestrian).map(|o| { let hits = s.obs.sensor.rays.iter().filter(|r| r.actor == Some(o.id)).count(); format!("d={:.0} hits={hits}", (o.pos()-s.obs.pose.pos()).norm()) }).collect();
            println!("T: {}\nG: {}\n   peds {:?}\n", s.template.split(" . scene").next().unwrap(), g.split(" . scene").next().unwrap(), peds);
        }
    }
}
