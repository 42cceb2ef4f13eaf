//! Junction hazards: cross traffic hidden behind corner buildings that runs the
//! red light or the stop sign (signalised and unsignalised junction crossing),
//! and an oncoming vehicle that turns left across the route without yielding.

use serde::{Deserialize, Serialize};

use super::{DEFAULT_TIMEOUT_S, Phase, ScenarioInstance, ScenarioSpec, Side, Trigger};
use crate::actors::ActorRef;
use crate::actors::traffic::Behavior;
use crate::map::{LaneId, LaneKind, Turn};
use crate::rules::Idm;
use crate::world::World;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrossSpec {
    #[serde(default)]
    pub vehicle: usize,
    /// Which junction of the route (0 = the first).
    #[serde(default)]
    pub junction: usize,
    /// The side the cross traffic comes from, seen by the vehicle.
    #[serde(default = "left")]
    pub from: Side,
    #[serde(default = "cross_speed")]
    pub speed_mps: f64,
    /// Where the cross vehicle waits, metres before its stop line.
    #[serde(default = "cross_start")]
    pub start_m: f64,
    /// Distance to the conflict point that starts it; default from timing.
    #[serde(default)]
    pub trigger_m: Option<f64>,
    #[serde(default = "timeout")]
    pub timeout_s: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TurnSpec {
    #[serde(default)]
    pub vehicle: usize,
    #[serde(default)]
    pub junction: usize,
    #[serde(default = "turn_speed")]
    pub speed_mps: f64,
    #[serde(default = "turn_start")]
    pub start_m: f64,
    #[serde(default)]
    pub trigger_m: Option<f64>,
    #[serde(default = "timeout")]
    pub timeout_s: f64,
}

fn left() -> Side {
    Side::Left
}
fn cross_speed() -> f64 {
    11.0
}
fn cross_start() -> f64 {
    30.0
}
fn turn_speed() -> f64 {
    7.0
}
fn turn_start() -> f64 {
    20.0
}
fn timeout() -> f64 {
    DEFAULT_TIMEOUT_S
}

/// Seconds a vehicle starting from rest needs to cover `dist` with IDM's free-road acceleration towards `v0`.
fn time_to_cover(dist: f64, v0: f64) -> f64 {
    let idm = Idm::DEFAULT;
    let (mut x, mut v, mut t) = (0.0, 0.0, 0.0);
    while x < dist && t < 60.0 {
        v = (v + idm.free(v, v0) * 0.05).max(0.0);
        x += v * 0.05;
        t += 0.05;
    }
    t
}

/// Route arc length where the route's connector `ours` meets `theirs`, and how far along `theirs`.
fn conflict(world: &World, ours: LaneId, s_in: f64, theirs: LaneId) -> Option<(f64, f64)> {
    let a = &world.map.lanes[ours].path;
    let b = &world.map.lanes[theirs].path;
    let mut best: Option<(f64, f64, f64)> = None;
    let n = (a.len() / 0.25) as usize;
    for k in 0..=n {
        let s = k as f64 * 0.25;
        let pr = b.project(a.point_at(s));
        if pr.distance < 1.0 && best.is_none_or(|(_, _, d)| pr.distance < d) {
            best = Some((s, pr.s, pr.distance));
        }
    }
    best.map(|(s, t, _)| (s_in + s, t))
}

struct Placed {
    lane: LaneId,
    connector: LaneId,
    conflict_s: f64,
    along: f64,
}

fn place(world: &World, vehicle: usize, junction: usize, arm_of: impl Fn(crate::map::Dir) -> crate::map::Dir, lane_index: impl Fn(usize) -> usize, turn: Turn) -> Result<Placed, String> {
    let route = &world.cavs[vehicle].route;
    let rj = *route
        .junctions
        .get(junction)
        .ok_or_else(|| format!("junction = {junction}, but the route passes {} junctions", route.junctions.len()))?;
    let map = &world.map;
    let LaneKind::Junction { from, .. } = map.lanes[rj.connector].kind else {
        return Err("internal: route junction without connector".into());
    };
    let heading = map.lanes[from].heading().ok_or("internal: connector from a junction lane")?;
    let arm = arm_of(heading);
    let road = map.junctions[rj.node].arms[arm.index()].ok_or_else(|| format!("the junction has no {arm:?} arm"))?;
    let n = map.roads[road].lanes_per_dir;
    let lane = map.approach_lane(rj.node, arm, lane_index(n)).ok_or("no approach lane on that arm")?;
    let connector = map.lanes[lane]
        .next
        .iter()
        .copied()
        .find(|&c| map.lanes[c].turn() == Some(turn))
        .ok_or_else(|| format!("no {turn:?} connector from that arm"))?;
    if !map.lanes[rj.connector].conflicts.contains(&connector) {
        return Err("that traffic would not cross the route here".into());
    }
    let (conflict_s, along) = conflict(world, rj.connector, rj.s_in, connector).ok_or("paths do not meet")?;
    Ok(Placed { lane, connector, conflict_s, along })
}

fn hazard_vehicle(world: &mut World, p: &Placed, start_m: f64, speed: f64, turn: Turn) -> Result<ActorRef, String> {
    let len = world.map.lanes[p.lane].path.len();
    if !(start_m.is_finite() && start_m > 3.0 && start_m < len - 3.0) {
        return Err(format!("start_m = {start_m} must lie on the approach (3 to {:.0} m)", len - 3.0));
    }
    if !(speed.is_finite() && speed > 1.0 && speed < 25.0) {
        return Err(format!("speed_mps = {speed} must be between 1 and 25"));
    }
    let behavior = Behavior { obey_rules: false, yields: false, hold: true, speed: Some(speed), turn: Some(turn), ..Behavior::BACKGROUND };
    let s = len - start_m;
    let start = world.map.lanes[p.lane].path.point_at(s);
    let conflict_pt = world.map.lanes[p.connector].path.point_at(p.along);
    world.keep_clear(start, 30.0);
    world.keep_clear(conflict_pt, 20.0);
    let v = world.add_vehicle(p.lane, s, 0.0, speed, behavior);
    if let ActorRef::Vehicle(i) = v {
        world.vehicles[i as usize].next = Some(p.connector);
        world.vehicles[i as usize].threat = Some([conflict_pt.x, conflict_pt.y]);
    }
    Ok(v)
}

pub fn spawn_cross(world: &mut World, spec: &ScenarioSpec, s: &CrossSpec) -> Result<ScenarioInstance, String> {
    let from = s.from;
    // Traffic from the left uses the arm to the left of our heading; its kerb lane is crossed first.
    let p = place(
        world,
        s.vehicle,
        s.junction,
        |h| match from {
            Side::Left => h.left(),
            Side::Right => h.right(),
        },
        |n| match from {
            Side::Left => n - 1,
            Side::Right => 0,
        },
        Turn::Straight,
    )?;
    let v = hazard_vehicle(world, &p, s.start_m, s.speed_mps, Turn::Straight)?;
    let within = time_to_cover(s.start_m + p.along, s.speed_mps);
    Ok(instance(spec, s.vehicle, p.conflict_s, within, s.trigger_m, s.timeout_s, v))
}

pub fn spawn_turn(world: &mut World, spec: &ScenarioSpec, s: &TurnSpec) -> Result<ScenarioInstance, String> {
    // Oncoming traffic comes in on the arm ahead of us and turns left from its inner lane.
    let p = place(world, s.vehicle, s.junction, |h| h, |_| 0, Turn::Left)?;
    let v = hazard_vehicle(world, &p, s.start_m, s.speed_mps, Turn::Left)?;
    let within = time_to_cover(s.start_m + p.along, s.speed_mps);
    Ok(instance(spec, s.vehicle, p.conflict_s, within, s.trigger_m, s.timeout_s, v))
}

fn instance(spec: &ScenarioSpec, vehicle: usize, conflict_s: f64, within_s: f64, trigger_m: Option<f64>, timeout_s: f64, v: ActorRef) -> ScenarioInstance {
    ScenarioInstance {
        spec: spec.clone(),
        phase: Phase::Armed,
        vehicle,
        // The vehicle front should reach the conflict point with the hazard; aim at its centre arriving.
        trigger: Trigger::Arrival { s: conflict_s, within_s, min_speed: 3.0, distance: trigger_m },
        hazard_s: conflict_s,
        timeout_s,
        actors: vec![v],
        release_at: None,
        target: None,
    }
}

pub fn fire(inst: &mut ScenarioInstance, world: &mut World) {
    if let Some(&ActorRef::Vehicle(i)) = inst.actors.first() {
        if let Some(v) = world.vehicles.get_mut(i as usize) {
            v.behavior.hold = false;
        }
    }
}
