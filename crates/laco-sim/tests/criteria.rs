//! Every infraction detector and termination rule, each with a constructed situation.

use std::sync::Arc;

use laco_sim::actors::traffic::Behavior;
use laco_sim::actors::walker::WalkMode;
use laco_sim::actors::{ActorClass, Control};
use laco_sim::geom::{Pose2, Vec2};
use laco_sim::map::{Dir, LightState, Map, Turn};
use laco_sim::route::{Route, RouteSpec, RouteStart};
use laco_sim::scenario::ScenarioSpec;
use laco_sim::scoring::{InfractionKind, ScoringProtocol, Termination};
use laco_sim::world::{Density, Timing, World, WorldSetup};

fn map() -> Arc<Map> {
    Arc::new(Map::default_map().expect("default map"))
}

fn spec(junction: [usize; 2], arm: Dir, lane: usize, distance_m: f64, turn: Turn) -> RouteSpec {
    RouteSpec { start: RouteStart { junction, arm, lane, distance_m }, turns: vec![turn], end_m: 40.0 }
}

/// An empty town (no background actors) with one connected vehicle on `route`.
fn world_with(map: &Arc<Map>, route: &RouteSpec, scenarios: Vec<ScenarioSpec>, protocol: ScoringProtocol) -> World {
    let route = Route::plan(map, route).expect("route plans");
    let setup = WorldSetup {
        routes: vec![route],
        scenarios,
        density: Density { vehicles: 0, pedestrians: 0, cyclists: 0, rule_breaker_share: 0.0 },
        timing: Timing::default(),
        seed: 7,
        protocol,
    };
    World::new(map.clone(), setup).expect("world builds")
}

fn empty_world(map: &Arc<Map>, route: &RouteSpec) -> World {
    world_with(map, route, Vec::new(), ScoringProtocol::paper())
}

fn step_n(w: &mut World, c: Control, n: usize) {
    for _ in 0..n {
        w.step(&[c]);
    }
}

const GO: Control = Control { steer: 0.0, throttle: 0.6, brake: 0.0 };

/// Moves the vehicle along its route to arc length `s` in hops of 5 m (so its progress
/// is tracked), braking, and leaves it there with `speed`.
fn advance_to(w: &mut World, s: f64, speed: f64) {
    let mut x = w.cavs[0].progress();
    loop {
        x = (x + 5.0).min(s);
        let p = w.cavs[0].route.path.point_at(x);
        let h = w.cavs[0].route.path.heading_at(x);
        w.teleport_cav(0, Pose2::new(p.x, p.y, h), if x >= s { speed } else { 0.0 });
        if x >= s {
            return;
        }
        w.step(&[Control::STOP]);
    }
}

/// Route arc length `back` metres before the first stop line.
fn before_line(w: &World, back: f64) -> f64 {
    w.cavs[0].route.stops[0].s - back
}

fn count(w: &World, k: InfractionKind) -> u32 {
    w.cavs[0].criteria.infractions.count(k)
}

#[test]
fn collision_with_a_pedestrian_is_classified_and_knocks_it_down() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    let ahead = w.cavs[0].state.pose.to_world(Vec2::new(2.5, 0.0));
    w.add_walker(ActorClass::Pedestrian, ahead, 0.0, 1.0, WalkMode::Idle);
    step_n(&mut w, Control::STOP, 2);
    assert_eq!(count(&w, InfractionKind::CollisionPedestrian), 1);
    assert!(w.walkers[0].is_down());
    // The same contact is not counted twice.
    step_n(&mut w, Control::STOP, 5);
    assert_eq!(w.cavs[0].criteria.infractions.total(), 1);
}

#[test]
fn collisions_with_cyclists_and_vehicles_count_as_vehicle_collisions() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    let beside = w.cavs[0].state.pose.to_world(Vec2::new(0.0, -1.2));
    w.add_walker(ActorClass::Cyclist, beside, 0.0, 4.0, WalkMode::Idle);
    step_n(&mut w, Control::STOP, 1);
    assert_eq!(count(&w, InfractionKind::CollisionVehicle), 1);

    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    let lane = w.cavs[0].route.pieces[0].lane;
    let s = w.cavs[0].route.pieces[0].lane_s0 + 3.0;
    w.add_vehicle(lane, s, 0.0, 0.0, Behavior { parked: true, ..Behavior::BACKGROUND });
    step_n(&mut w, Control::STOP, 1);
    assert_eq!(count(&w, InfractionKind::CollisionVehicle), 1);
    assert_eq!(count(&w, InfractionKind::CollisionPedestrian), 0);
}

#[test]
fn collision_with_a_static_object_is_a_static_collision() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    let ahead = w.cavs[0].state.pose.to_world(Vec2::new(3.0, 0.0));
    w.add_static(None, ahead, 0.0, [2.0, 2.0]);
    step_n(&mut w, Control::STOP, 1);
    assert_eq!(count(&w, InfractionKind::CollisionStatic), 1);
}

/// Waits (braking) until the route's first light shows `state` for the vehicle.
fn wait_for_light(w: &mut World, state: LightState) {
    let lane = w.cavs[0].route.stops[0].lane;
    for _ in 0..400 {
        if w.map.light_for(lane, w.time) == Some(state) && w.map.light_for(lane, w.time + 3.0) == Some(state) {
            return;
        }
        w.step(&[Control::STOP]);
    }
    panic!("light never showed {state:?}");
}

#[test]
fn crossing_the_stop_line_on_red_is_a_red_light_infraction_once() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    wait_for_light(&mut w, LightState::Red);
    let s = before_line(&w, 3.0);
    advance_to(&mut w, s, 6.0);
    step_n(&mut w, GO, 10);
    assert_eq!(count(&w, InfractionKind::RedLight), 1);
}

#[test]
fn crossing_on_green_is_no_infraction() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    wait_for_light(&mut w, LightState::Green);
    let s = before_line(&w, 3.0);
    advance_to(&mut w, s, 6.0);
    step_n(&mut w, GO, 10);
    assert_eq!(w.cavs[0].criteria.infractions.total(), 0);
}

#[test]
fn rolling_through_a_stop_sign_is_an_infraction_and_stopping_is_not() {
    let m = map();
    // [0, 1] is an all-way stop.
    let route = spec([0, 1], Dir::South, 1, 50.0, Turn::Straight);
    let mut w = empty_world(&m, &route);
    let s = before_line(&w, 5.0);
    advance_to(&mut w, s, 5.0);
    step_n(&mut w, GO, 12);
    assert_eq!(count(&w, InfractionKind::StopSign), 1);

    let mut w = empty_world(&m, &route);
    let s = before_line(&w, 2.0);
    advance_to(&mut w, s, 0.0);
    step_n(&mut w, Control::STOP, 3);
    step_n(&mut w, GO, 15);
    assert!(w.cavs[0].progress() > w.cavs[0].route.stops[0].s, "it drove on");
    assert_eq!(count(&w, InfractionKind::StopSign), 0);
}

#[test]
fn a_scenario_not_passed_in_time_is_a_scenario_timeout() {
    let m = map();
    let route = spec([1, 1], Dir::South, 1, 60.0, Turn::Straight);
    let scen: ScenarioSpec = toml::from_str(
        "kind = \"pedestrian_emerge\"\nat_m = 30.0\ntrigger_m = 15.0\ntimeout_s = 2.0\n",
    )
    .expect("scenario parses");
    let mut w = world_with(&m, &route, vec![scen], ScoringProtocol::paper());
    // Drive up to the trigger, then stand.
    advance_to(&mut w, 17.0, 0.0);
    step_n(&mut w, Control::STOP, 5);
    assert!(w.scenarios[0].triggered_at.is_some());
    step_n(&mut w, Control::STOP, 30);
    assert_eq!(count(&w, InfractionKind::ScenarioTimeout), 1);
}

#[test]
fn failure_to_yield_to_emergency_vehicles_never_fires_as_none_are_modelled() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    step_n(&mut w, GO, 50);
    assert_eq!(count(&w, InfractionKind::YieldEmergency), 0);
}

#[test]
fn driving_outside_the_route_lanes_is_reported_as_lane_departure() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 60.0, Turn::Straight));
    step_n(&mut w, GO, 10);
    assert!(w.cavs[0].criteria.outside_route_lanes_pct() < 1e-9);
    // Into the opposite carriageway, parallel to the route.
    let pose = w.cavs[0].state.pose;
    let opposite = pose.to_world(Vec2::new(0.0, 8.75));
    w.teleport_cav(0, Pose2::new(opposite.x, opposite.y, pose.yaw), 6.0);
    step_n(&mut w, GO, 10);
    assert!(w.cavs[0].criteria.outside_route_lanes_pct() > 30.0);
    // Not penalised by the paper's protocol.
    assert_eq!(w.cavs[0].criteria.infractions.total(), 0);
}

#[test]
fn deviating_more_than_50_m_ends_the_route() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    let pose = w.cavs[0].state.pose;
    let far = pose.to_world(Vec2::new(0.0, -60.0));
    w.teleport_cav(0, Pose2::new(far.x, far.y, pose.yaw), 0.0);
    step_n(&mut w, Control::STOP, 1);
    assert_eq!(w.cavs[0].criteria.termination, Some(Termination::RouteDeviation));
    assert!(!w.cavs[0].active());
}

#[test]
fn standing_still_for_more_than_30_s_is_blocked() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    step_n(&mut w, Control::STOP, 295);
    assert_eq!(w.cavs[0].criteria.termination, None, "not yet at 29.5 s");
    step_n(&mut w, Control::STOP, 10);
    assert_eq!(w.cavs[0].criteria.termination, Some(Termination::Blocked));
}

#[test]
fn exceeding_the_route_time_is_a_route_timeout() {
    let m = map();
    let protocol = ScoringProtocol { route_timeout_s_per_m: 0.0, route_timeout_base_s: 5.0, ..ScoringProtocol::paper() };
    let mut w = world_with(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight), Vec::new(), protocol);
    // Creep along (never blocked) until the 5 s budget is spent.
    step_n(&mut w, Control { steer: 0.0, throttle: 0.25, brake: 0.0 }, 60);
    assert_eq!(w.cavs[0].criteria.termination, Some(Termination::RouteTimeout));
}

#[test]
fn reaching_the_end_completes_the_route_with_full_completion() {
    let m = map();
    let mut w = empty_world(&m, &spec([1, 1], Dir::South, 1, 50.0, Turn::Straight));
    let len = w.cavs[0].route.len();
    advance_to(&mut w, len - 6.0, 5.0);
    step_n(&mut w, GO, 20);
    assert_eq!(w.cavs[0].criteria.termination, Some(Termination::Completed));
    let score = ScoringProtocol::paper().score(&w.cavs[0].summary());
    assert_eq!(score.rc, 100.0);
    assert!(score.success);
}
