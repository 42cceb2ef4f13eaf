//! Junction hazards: cross traffic hidden behind corner buildings that runs the
//! red light or the stop sign (signalised and unsignalised junction crossing),
//! and an oncoming vehicle that turns left across the route without yielding.

use serde::{Deserialize, Serialize};

use super::{DEFAULT_TIMEOUT_S, ScenarioInstance, ScenarioSpec, Side, Trigger};
use crate::actors::ActorRef;
use crate::actors::traffic::Behavior;
use crate::map::{LaneId, LaneKind, Turn};
use crate::rules::Idm;
use super::Stage;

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
    /// What the cross vehicle does; default straight on, or a left turn from the stem of a T.
    #[serde(default)]
    pub turn: Option<Turn>,
    /// A hedge on the sidewalk corner between the route and the cross traffic, hiding it
    /// until the last moment (default true).
    #[serde(default = "yes")]
    pub corner_hedge: bool,
    /// At a signal, retime it so the vehicle meets green when it arrives (default true), as
    /// CARLA's junction scenarios do: otherwise the vehicle usually stops at red and the
    /// red-light runner passes harmlessly.
    #[serde(default = "yes")]
    pub green_on_arrival: bool,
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
    /// As for [`CrossSpec::green_on_arrival`].
    #[serde(default = "yes")]
    pub green_on_arrival: bool,
    #[serde(default = "turn_speed")]
    pub speed_mps: f64,
    #[serde(default = "turn_start")]
    pub start_m: f64,
    #[serde(default)]
    pub trigger_m: Option<f64>,
    #[serde(default = "timeout")]
    pub timeout_s: f64,
}

fn yes() -> bool {
    true
}
fn left() -> Side {
    Side::Left
}
fn cross_speed() -> f64 {
    14.0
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
fn conflict(world: &dyn Stage, ours: LaneId, s_in: f64, theirs: LaneId) -> Option<(f64, f64)> {
    let a = &world.map().lanes[ours].path;
    let b = &world.map().lanes[theirs].path;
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
    /// The route's own approach lane, when it has a light.
    light: Option<LaneId>,
    conflict_point: crate::geom::Vec2,
}

fn place(world: &dyn Stage, vehicle: usize, junction: usize, arm_of: impl Fn(crate::map::Dir) -> crate::map::Dir, lane_index: impl Fn(usize) -> usize, turn: Turn) -> Result<Placed, String> {
    let route = &world.cavs()[vehicle].route;
    let rj = *route
        .junctions
        .get(junction)
        .ok_or_else(|| format!("junction = {junction}, but the route passes {} junctions", route.junctions.len()))?;
    let map = &world.map();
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
    let light = match map.lanes[from].approach.map(|a| a.control) {
        Some(crate::map::JunctionControl::Signal) => Some(from),
        Some(crate::map::JunctionControl::Stop) => {
            return Err("the route stops at this junction, so cross traffic cannot surprise it; use a signal or the major road of a two-way stop".into());
        }
        _ => None,
    };
    let conflict_point = map.lanes[connector].path.point_at(along);
    Ok(Placed { lane, connector, conflict_s, along, light, conflict_point })
}

fn hazard_vehicle(world: &mut dyn Stage, p: &Placed, start_m: f64, speed: f64, turn: Turn) -> Result<ActorRef, String> {
    let len = world.map().lanes[p.lane].path.len();
    if !(start_m.is_finite() && start_m > 3.0 && start_m < len - 3.0) {
        return Err(format!("start_m = {start_m} must lie on the approach (3 to {:.0} m)", len - 3.0));
    }
    if !(speed.is_finite() && speed > 1.0 && speed < 25.0) {
        return Err(format!("speed_mps = {speed} must be between 1 and 25"));
    }
    // It ignores lights, signs and right of way, but does not drive into the back of anyone.
    let behavior = Behavior { obey_rules: false, hold: true, speed: Some(speed), turn: Some(turn), ..Behavior::BACKGROUND };
    let s = len - start_m;
    let start = world.map().lanes[p.lane].path.point_at(s);
    let conflict_pt = world.map().lanes[p.connector].path.point_at(p.along);
    world.keep_clear(start, 30.0);
    world.keep_clear(conflict_pt, 20.0);
    let v = world.add_vehicle(p.lane, s, 0.0, speed, behavior);
    if let ActorRef::Vehicle(i) = v
        && let Some(hazard) = world.vehicle_mut(i as usize)
    {
        hazard.params.top_speed = 20.0;
        hazard.next = Some(p.connector);
        hazard.threat = Some([conflict_pt.x, conflict_pt.y]);
    }
    Ok(v)
}

pub(crate) fn spawn_cross(world: &mut dyn Stage, spec: &ScenarioSpec, s: &CrossSpec) -> Result<ScenarioInstance, String> {
    let from = s.from;
    // Traffic from the left uses the arm to the left of our heading; its kerb lane is crossed first.
    let arm_of = |h: crate::map::Dir| match from {
        Side::Left => h.left(),
        Side::Right => h.right(),
    };
    let lane_of = |n: usize| match from {
        Side::Left => n - 1,
        Side::Right => 0,
    };
    let (p, turn) = match s.turn {
        Some(t) => (place(world, s.vehicle, s.junction, arm_of, lane_of, t)?, t),
        None => match place(world, s.vehicle, s.junction, arm_of, lane_of, Turn::Straight) {
            Ok(p) => (p, Turn::Straight),
            // The stem of a T has no straight on: the hazard turns left across the route.
            Err(_) => (place(world, s.vehicle, s.junction, arm_of, |_| 0, Turn::Left)?, Turn::Left),
        },
    };
    let v = hazard_vehicle(world, &p, s.start_m, s.speed_mps, turn)?;
    if s.green_on_arrival {
        green_on_arrival(world, s.vehicle, s.junction);
    }
    if s.corner_hedge {
        corner_hedge(world, s.vehicle, s.junction, from);
    }
    // Hidden behind buildings, it is launched at speed when triggered.
    let within = (s.start_m + p.along) / s.speed_mps;
    Ok(instance(spec, s.vehicle, &p, within, s.trigger_m, s.timeout_s, v))
}

pub(crate) fn spawn_turn(world: &mut dyn Stage, spec: &ScenarioSpec, s: &TurnSpec) -> Result<ScenarioInstance, String> {
    // Oncoming traffic comes in on the arm ahead of us and turns left from its inner lane.
    let p = place(world, s.vehicle, s.junction, |h| h, |_| 0, Turn::Left)?;
    let v = hazard_vehicle(world, &p, s.start_m, s.speed_mps, Turn::Left)?;
    if s.green_on_arrival {
        green_on_arrival(world, s.vehicle, s.junction);
    }
    let within = time_to_cover(s.start_m + p.along, s.speed_mps);
    Ok(instance(spec, s.vehicle, &p, within, s.trigger_m, s.timeout_s, v))
}

/// Expected time for a vehicle starting at rest to reach a stop line `d` metres away
/// (cruising at 8 m/s after accelerating at about 3 m/s²).
fn expected_arrival_s(d: f64) -> f64 {
    d / 8.0 + 1.3
}

/// Retimes the signal of the route's junction so its approach turns green about 4 s before
/// the first connected vehicle on it is expected there (before it would start to brake).
fn green_on_arrival(world: &mut dyn Stage, vehicle: usize, junction: usize) {
    let route = &world.cavs()[vehicle].route;
    let Some(rj) = route.junctions.get(junction).copied() else { return };
    let Some(stop) = route.stops.iter().find(|st| st.node == rj.node).copied() else { return };
    if stop.control != crate::map::JunctionControl::Signal {
        return;
    }
    let Some(heading) = world.map().lanes[stop.lane].heading() else { return };
    let plan = world.map().signals;
    // Green for the first connected vehicle on this approach (the others follow it).
    let first = world
        .cavs()
        .iter()
        .filter_map(|c| c.route.stops.iter().find(|st| st.lane == stop.lane).map(|st| expected_arrival_s(st.s)))
        .fold(expected_arrival_s(stop.s), f64::min);
    let t = first - 4.0;
    let half = plan.green_s + plan.yellow_s + plan.all_red_s;
    let shift = if heading.is_vertical() { 0.0 } else { half };
    let offset = (-t - shift).rem_euclid(plan.cycle_s());
    world.set_signal_offset(rj.node, offset);
}

/// A hedge filling the sidewalk corner between the route's approach and the arm on `side`.
fn corner_hedge(world: &mut dyn Stage, vehicle: usize, junction: usize, side: Side) {
    let route = &world.cavs()[vehicle].route;
    let Some(rj) = route.junctions.get(junction).copied() else { return };
    let map = world.map().clone();
    let LaneKind::Junction { from, .. } = map.lanes[rj.connector].kind else { return };
    let Some(heading) = map.lanes[from].heading() else { return };
    let arm = match side {
        Side::Left => heading.left(),
        Side::Right => heading.right(),
    };
    let j = &map.junctions[rj.node];
    let half = |d: crate::map::Dir| j.arms[d.index()].map_or(0.0, |r| map.roads[r].lanes_per_dir as f64 * map.lane_width);
    // Half-width of our road (measured along the cross arm) and of the cross road (along our heading).
    let ours = half(heading.opposite());
    let cross = half(arm);
    let edge = 0.75;
    let size = map.sidewalk_width + 1.0 - edge;
    let c = j.center + arm.unit() * (ours + edge + 0.5 * size) - heading.unit() * (cross + edge + 0.5 * size);
    world.add_static(Some(crate::map::PropKind::Hedge), c, 0.0, [size, size]);
}

fn instance(spec: &ScenarioSpec, vehicle: usize, p: &Placed, within_s: f64, trigger_m: Option<f64>, timeout_s: f64, v: ActorRef) -> ScenarioInstance {
    // The vehicle's centre should reach the conflict point together with the hazard.
    let trigger = Trigger::Arrival { s: p.conflict_s, within_s, distance: trigger_m, light: p.light };
    let mut inst = ScenarioInstance::new(spec, vehicle, trigger, p.conflict_s, timeout_s, vec![v]);
    inst.target = Some(p.conflict_point);
    inst.lane = Some(p.connector);
    inst
}

pub fn fire(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    let launch = matches!(inst.spec, ScenarioSpec::OccludedJunction(_));
    sync(inst, world);
    if let Some(&ActorRef::Vehicle(i)) = inst.actors.first() {
        if let Some(v) = world.vehicle_mut(i as usize) {
            v.behavior.hold = false;
            if launch {
                v.state.speed = v.behavior.speed.unwrap_or(v.desired_speed);
            }
        }
    }
}

/// Paces the hazard so it reaches the conflict point when the vehicle does (CARLA's
/// SyncArrival), until it is close enough to be seen; then it keeps its speed.
pub fn sync(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    let (Some(&ActorRef::Vehicle(i)), Some(conflict)) = (inst.actors.first(), inst.target) else { return };
    let Some(cav) = world.cavs().get(inst.vehicle) else { return };
    let d_ego = inst.hazard_s - cav.progress();
    let eta = crate::rules::arrival_time(d_ego, cav.state.speed);
    let exit = inst.lane.and_then(|c| world.map().lanes[c].next.first().copied());
    let Some(v) = world.vehicle_mut(i as usize) else { return };
    // Once through the junction it is ordinary traffic again.
    if exit == Some(v.lane) {
        v.behavior = Behavior::BACKGROUND;
        v.threat = None;
        return;
    }
    let d_haz = (conflict - v.state.pose.pos()).norm();
    if d_haz < SYNC_UNTIL_M || d_ego <= 0.0 {
        return;
    }
    let (lo, hi) = SYNC_SPEED;
    v.behavior.speed = Some((d_haz / eta.max(0.1)).clamp(lo, hi));
}

/// The hazard stops pacing itself this close to the conflict point (it may be seen from here).
const SYNC_UNTIL_M: f64 = 25.0;
/// Speeds the hazard may take while pacing itself, m/s.
const SYNC_SPEED: (f64, f64) = (10.0, 16.0);
