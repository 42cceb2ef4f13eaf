//! The route suites load, and the experts meet the bars on the quick suite:
//! the privileged expert drives well, the sensor expert does clearly worse on the
//! routes whose hazards are hidden from it, and sharing detections between the
//! vehicles closes most of that gap (what the suite is for).

use std::sync::Arc;

use laco_sim::episode::{EpisodeConfig, simulate_suite};
use laco_sim::expert::DriverKind;
use laco_sim::map::Map;
use laco_sim::suite::Suite;

fn map() -> Arc<Map> {
    Arc::new(Map::default_map().expect("default map"))
}

#[test]
fn built_in_suites_have_the_benchmark_sizes() {
    let m = map();
    let full = Suite::load("full", &m).expect("full");
    let quick = Suite::load("quick", &m).expect("quick");
    let smoke = Suite::load("smoke", &m).expect("smoke");
    assert_eq!(full.routes.len(), 32);
    assert_eq!(quick.routes.len(), 10);
    assert_eq!(smoke.routes.len(), 1);
    assert!(full.routes.iter().filter(|r| r.hidden_hazard()).count() >= 16, "many hidden-hazard routes");
    for r in &full.routes {
        let routes = Suite::plan_vehicles(&m, r, 2).expect("two vehicles plan");
        for route in routes {
            assert!(route.len() > 80.0 && route.len() < 220.0, "{}: {:.0} m", r.name, route.len());
        }
    }
}

#[test]
fn four_vehicles_fit_on_every_route_and_eight_on_two_lane_starts() {
    let m = map();
    let full = Suite::load("full", &m).expect("full");
    for r in &full.routes {
        let node = m.junction_at(r.start.junction).expect("junction");
        let lanes = m.roads[node.arms[r.start.arm.index()].expect("arm")].lanes_per_dir;
        let n = if lanes >= 2 { 8 } else { 4 };
        let routes = Suite::plan_vehicles(&m, r, n).unwrap_or_else(|e| panic!("{}: {e}", r.name));
        // No two vehicles start on top of each other (side by side in two lanes is 3.5 m).
        for (i, a) in routes.iter().enumerate() {
            for b in &routes[i + 1..] {
                assert!((a.path.start() - b.path.start()).norm() > 3.0, "{}", r.name);
            }
        }
    }
}

#[test]
fn privileged_drives_well_and_sensor_suffers_from_hidden_hazards() {
    let m = map();
    let quick = Suite::load("quick", &m).expect("quick");
    let run = |driver, share_perception| {
        let cfg = EpisodeConfig { driver, seed: 0, share_perception, ..EpisodeConfig::default() };
        simulate_suite(m.clone(), &quick, &cfg, &laco_sim::expert::experts(cfg.driver), 2, &|_, _| {}).expect("suite runs")
    };
    let privileged = run(DriverKind::Privileged, false);
    let sensor = run(DriverKind::Sensor, false);
    let sharing = run(DriverKind::Sensor, true);
    assert!(privileged.mean.ds >= 85.0, "privileged DS {:.2}", privileged.mean.ds);
    let (ph, sh) = (privileged.mean_where(true).ds, sensor.mean_where(true).ds);
    assert!(sh <= ph - 10.0, "hidden hazards: privileged {ph:.2}, sensor {sh:.2}");
    // What one vehicle sees helps the other: sharing detections recovers most of the gap.
    let shared = sharing.mean_where(true).ds;
    assert!(shared >= sh + 10.0, "hidden hazards: sensor {sh:.2}, with shared perception {shared:.2}");
    // Every scenario of the quick suite fires under both drivers.
    for r in privileged.routes.iter().chain(&sensor.routes) {
        for s in &r.scenarios {
            assert!(s.triggered_at_s.is_some(), "{}: {} never fired", r.route, s.kind);
        }
    }
}

#[test]
fn the_same_seed_gives_the_same_results_and_another_seed_other_traffic() {
    let m = map();
    let smoke = Suite::load("quick", &m).expect("quick");
    let run = |seed| {
        let cfg = EpisodeConfig { driver: DriverKind::Sensor, seed, ..EpisodeConfig::default() };
        let r = simulate_suite(m.clone(), &smoke, &cfg, &laco_sim::expert::experts(cfg.driver), 2, &|_, _| {}).expect("suite runs");
        serde_json::to_string(&r).expect("serialises")
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
}
