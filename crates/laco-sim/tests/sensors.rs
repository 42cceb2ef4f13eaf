//! Sensors see through rapier's geometry: what stands behind a building or a prop is not seen.

use std::sync::Arc;

use laco_sim::actors::walker::WalkMode;
use laco_sim::actors::{ActorClass, ActorRef};
use laco_sim::geom::Vec2;
use laco_sim::map::{Dir, Map, Turn};
use laco_sim::route::{Route, RouteSpec, RouteStart};
use laco_sim::scoring::ScoringProtocol;
use laco_sim::sensors::{HitClass, RigSpec};
use laco_sim::world::{Density, Timing, World, WorldSetup};

fn empty_world() -> World {
    let map = Arc::new(Map::default_map().expect("default map"));
    let spec = RouteSpec {
        start: RouteStart { junction: [1, 1], arm: Dir::South, lane: 1, distance_m: 60.0 },
        turns: vec![Turn::Straight],
        end_m: 40.0,
    };
    let setup = WorldSetup {
        routes: vec![Route::plan(&map, &spec).expect("route")],
        scenarios: Vec::new(),
        density: Density { vehicles: 0, pedestrians: 0, cyclists: 0, rule_breaker_share: 0.0 },
        timing: Timing::default(),
        seed: 1,
        protocol: ScoringProtocol::paper(),
    };
    World::new(map, setup).expect("world")
}

fn sees(w: &World, who: ActorRef) -> bool {
    w.observe(0, &RigSpec::front()).sensor.detections.iter().any(|d| d.id == who)
}

#[test]
fn an_object_behind_a_wall_is_not_seen_and_one_in_the_open_is() {
    let mut w = empty_world();
    let pose = w.cavs[0].state.pose;
    // A wall 15 m ahead, a pedestrian 25 m ahead right behind it, another 25 m ahead off to the side.
    w.add_static(None, pose.to_world(Vec2::new(15.0, 0.0)), pose.yaw, [1.0, 6.0]);
    let hidden = w.add_walker(ActorClass::Pedestrian, pose.to_world(Vec2::new(25.0, 0.0)), 0.0, 1.0, WalkMode::Idle);
    let open = w.add_walker(ActorClass::Pedestrian, pose.to_world(Vec2::new(25.0, 12.0)), 0.0, 1.0, WalkMode::Idle);
    w.step(&[laco_sim::actors::Control::STOP]);
    assert!(!sees(&w, hidden), "the wall hides it");
    assert!(sees(&w, open), "nothing hides it");
}

#[test]
fn buildings_of_the_map_occlude() {
    let mut w = empty_world();
    let pose = w.cavs[0].state.pose;
    // The first building whose centre lies ahead within the camera's field of view.
    let b = w
        .map
        .buildings
        .iter()
        .copied()
        .find(|b| {
            let l = pose.to_local(b.center());
            l.x > 10.0 && l.x < 45.0 && (l.y / l.x).abs() < 1.0
        })
        .expect("a building ahead");
    // A pedestrian just behind the building's far side on the line of sight.
    let c = b.center();
    let d = (c - pose.pos()).normalize();
    let behind = c + d * (0.5 * b.width().max(b.height()) + 3.0);
    let hidden = w.add_walker(ActorClass::Pedestrian, behind, 0.0, 1.0, WalkMode::Idle);
    w.step(&[laco_sim::actors::Control::STOP]);
    assert!(!sees(&w, hidden));
    // The rays towards the building hit something static there.
    let obs = w.observe(0, &RigSpec::front());
    let bearing = pose.dir_to_local(d);
    let bearing = bearing.y.atan2(bearing.x) as f32;
    let ray = obs.sensor.rays.iter().min_by(|a, b| (a.bearing - bearing).abs().total_cmp(&(b.bearing - bearing).abs())).unwrap();
    assert_eq!(ray.class, HitClass::Static);
}

#[test]
fn observations_carry_tokens_and_the_hit_velocity() {
    let mut w = empty_world();
    let pose = w.cavs[0].state.pose;
    let walker = w.add_walker(ActorClass::Pedestrian, pose.to_world(Vec2::new(12.0, 0.0)), pose.yaw + std::f64::consts::FRAC_PI_2, 1.2, WalkMode::Idle);
    let ActorRef::Walker(i) = walker else { unreachable!() };
    // Make it walk across.
    let from = w.walkers[i as usize].pos;
    w.walkers[i as usize].mode = WalkMode::Crossing { from, to: from + pose.to_world(Vec2::new(0.0, 20.0)) - pose.pos(), s: 0.0, resume: None };
    w.step(&[laco_sim::actors::Control::STOP]);
    let obs = w.observe(0, &RigSpec::front());
    assert_eq!(obs.sensor.tokens.n, 64);
    assert_eq!(obs.sensor.tokens.data.len(), 64 * laco_sim::sensors::TOKEN_DIM);
    let hit = obs.sensor.rays.iter().find(|r| r.class == HitClass::Pedestrian).expect("the pedestrian is hit");
    // Walking to the ego's left at 1.2 m/s.
    assert!(hit.velocity[1] > 1.0, "{:?}", hit.velocity);
    assert!(obs.sensor.tokens.data.iter().all(|v| v.is_finite()));
}
