//! Trigger-based scenarios: hazards placed relative to a connected vehicle's
//! route that start when that vehicle comes within a configurable distance.
//!
//! Each kind is one module plus its entry in [`ScenarioSpec`]:
//! - [`emerge`]: a pedestrian or cyclist stepping out from behind an occluder;
//! - [`junction`]: cross traffic hidden by buildings running the light or the stop
//!   sign, and an oncoming vehicle turning across the route;
//! - [`lead`]: a vehicle ahead braking hard;
//! - [`obstacle`]: a broken-down vehicle blocking the lane.

pub mod emerge;
pub mod junction;
pub mod lead;
pub mod obstacle;

use serde::{Deserialize, Serialize};

use crate::actors::cav::Cav;
use crate::actors::traffic::{Behavior, TrafficVehicle};
use crate::actors::walker::{WalkMode, Walker};
use crate::actors::{ActorClass, ActorRef};
use crate::geom::Vec2;
use crate::map::{LaneId, LaneKind, Map, PropKind};
use crate::scoring::InfractionKind;

/// What a scenario needs of the world it is placed in and updates: the map, the clock,
/// the connected vehicles, and the road users it spawns and steers.
/// [`crate::world::World`] implements it, so this module never names the world.
pub trait Stage {
    fn map(&self) -> &Map;
    /// Simulated seconds since the start.
    fn time(&self) -> f64;
    fn cavs(&self) -> &[Cav];
    fn cav_mut(&mut self, v: usize) -> Option<&mut Cav>;
    /// Background vehicle `i` (a scenario's hazard vehicles among them).
    fn vehicle_mut(&mut self, i: usize) -> Option<&mut TrafficVehicle>;
    /// Pedestrian or cyclist `i`.
    fn walker_mut(&mut self, i: usize) -> Option<&mut Walker>;
    /// Adds a lane-following vehicle at arc length `s` of `lane`.
    fn add_vehicle(&mut self, lane: LaneId, s: f64, speed: f64, desired: f64, behavior: Behavior) -> ActorRef;
    /// Adds a building, prop or obstacle.
    fn add_static(&mut self, prop: Option<PropKind>, center: Vec2, heading: f64, size: [f64; 2]) -> ActorRef;
    fn add_walker(&mut self, class: ActorClass, pos: Vec2, heading: f64, speed: f64, mode: WalkMode) -> ActorRef;
    /// Keeps background traffic from spawning within `radius` of `p`.
    fn keep_clear(&mut self, p: Vec2, radius: f64);
    /// Retimes junction `node`'s signal plan: its offset, s.
    fn set_signal_offset(&mut self, node: usize, offset_s: f64);
}

/// One scenario as written in a route suite.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ScenarioSpec {
    PedestrianEmerge(emerge::EmergeSpec),
    CyclistEmerge(emerge::EmergeSpec),
    OccludedJunction(junction::CrossSpec),
    TurningVehicle(junction::TurnSpec),
    LeadBrake(lead::LeadBrakeSpec),
    ObstacleInLane(obstacle::ObstacleSpec),
}

impl ScenarioSpec {
    pub fn kind_name(&self) -> &'static str {
        match self {
            ScenarioSpec::PedestrianEmerge(_) => "pedestrian_emerge",
            ScenarioSpec::CyclistEmerge(_) => "cyclist_emerge",
            ScenarioSpec::OccludedJunction(_) => "occluded_junction",
            ScenarioSpec::TurningVehicle(_) => "turning_vehicle",
            ScenarioSpec::LeadBrake(_) => "lead_brake",
            ScenarioSpec::ObstacleInLane(_) => "obstacle_in_lane",
        }
    }

    /// Whether this kind hides its hazard from the vehicle it threatens by default.
    pub fn hides_hazard(&self) -> bool {
        matches!(
            self,
            ScenarioSpec::PedestrianEmerge(_)
                | ScenarioSpec::CyclistEmerge(_)
                | ScenarioSpec::OccludedJunction(_)
                | ScenarioSpec::LeadBrake(_)
        )
    }

    /// The connected vehicle whose route places and triggers the scenario.
    pub fn vehicle(&self) -> usize {
        match self {
            ScenarioSpec::PedestrianEmerge(s) | ScenarioSpec::CyclistEmerge(s) => s.vehicle,
            ScenarioSpec::OccludedJunction(s) => s.vehicle,
            ScenarioSpec::TurningVehicle(s) => s.vehicle,
            ScenarioSpec::LeadBrake(s) => s.vehicle,
            ScenarioSpec::ObstacleInLane(s) => s.vehicle,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Left,
    #[default]
    Right,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Phase {
    Armed,
    Triggered { at: f64 },
    Done,
}

/// What became of a scenario in an episode (reported with the route's results).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioOutcome {
    pub kind: String,
    pub vehicle: usize,
    /// Simulation time the hazard started, if it did.
    pub triggered_at_s: Option<f64>,
}

/// When a scenario fires.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Trigger {
    /// The vehicle's route progress reaches this arc length.
    Progress(f64),
    /// The vehicle would reach route arc length `s` within `within_s` seconds (accelerating
    /// if slow), or is closer than `distance` if given; and, when `light` names its approach
    /// lane, that lane's light is green (so the vehicle will not stop before the hazard).
    Arrival { s: f64, within_s: f64, distance: Option<f64>, light: Option<LaneId> },
}

/// A scenario placed in a world.
#[derive(Clone, Debug)]
pub struct ScenarioInstance {
    pub spec: ScenarioSpec,
    pub phase: Phase,
    pub vehicle: usize,
    pub trigger: Trigger,
    /// Route arc length of the hazard: passing it ends the scenario.
    pub hazard_s: f64,
    pub timeout_s: f64,
    pub actors: Vec<ActorRef>,
    /// Kind-specific timing (e.g. when a braking vehicle releases).
    pub release_at: Option<f64>,
    /// Kind-specific destination (e.g. where a crossing walker heads).
    pub target: Option<Vec2>,
    /// Kind-specific lane (e.g. the connector a hazard vehicle takes).
    pub lane: Option<LaneId>,
    pub triggered_at: Option<f64>,
}

impl ScenarioInstance {
    /// An armed scenario: it fires on `trigger` and is over once `vehicle` passes `hazard_s`.
    pub fn new(spec: &ScenarioSpec, vehicle: usize, trigger: Trigger, hazard_s: f64, timeout_s: f64, actors: Vec<ActorRef>) -> Self {
        Self {
            spec: spec.clone(),
            phase: Phase::Armed,
            vehicle,
            trigger,
            hazard_s,
            timeout_s,
            actors,
            release_at: None,
            target: None,
            lane: None,
            triggered_at: None,
        }
    }

    pub fn outcome(&self) -> ScenarioOutcome {
        ScenarioOutcome { kind: self.spec.kind_name().to_string(), vehicle: self.vehicle, triggered_at_s: self.triggered_at }
    }
}

/// Default time allowed to get past a triggered hazard before a scenario timeout.
pub const DEFAULT_TIMEOUT_S: f64 = 60.0;

/// Places a scenario's actors in the world.
pub(crate) fn spawn(world: &mut dyn Stage, spec: &ScenarioSpec) -> Result<ScenarioInstance, String> {
    let v = spec.vehicle();
    if v >= world.cavs().len() {
        return Err(format!("refers to vehicle {v}, but the episode has {} connected vehicles", world.cavs().len()));
    }
    match spec {
        ScenarioSpec::PedestrianEmerge(s) => emerge::spawn(world, spec, s, crate::actors::ActorClass::Pedestrian),
        ScenarioSpec::CyclistEmerge(s) => emerge::spawn(world, spec, s, crate::actors::ActorClass::Cyclist),
        ScenarioSpec::OccludedJunction(s) => junction::spawn_cross(world, spec, s),
        ScenarioSpec::TurningVehicle(s) => junction::spawn_turn(world, spec, s),
        ScenarioSpec::LeadBrake(s) => lead::spawn(world, spec, s),
        ScenarioSpec::ObstacleInLane(s) => obstacle::spawn(world, spec, s),
    }
}

/// Checks the trigger, fires, and judges the scenario timeout.
pub fn update(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    let Some(cav) = world.cavs().get(inst.vehicle) else { return };
    let progress = cav.progress();
    let active = cav.active();
    let speed = cav.state.speed;
    match inst.phase {
        Phase::Armed => {
            if !active {
                return;
            }
            let fire = match inst.trigger {
                Trigger::Progress(s) => progress >= s,
                Trigger::Arrival { s, within_s, distance, light } => {
                    let d = s - progress;
                    let green = light.is_none_or(|l| world.map().light_for(l, world.time()) == Some(crate::map::LightState::Green));
                    let near = match distance {
                        Some(limit) => d <= limit,
                        None => d > 0.0 && crate::rules::arrival_time(d, speed) <= within_s,
                    };
                    green && near
                }
            };
            if fire {
                inst.phase = Phase::Triggered { at: world.time() };
                inst.triggered_at = Some(world.time());
                fire_kind(inst, world);
            }
        }
        Phase::Triggered { at } => {
            tick_kind(inst, world);
            if progress > inst.hazard_s + 5.0 || !active {
                inst.phase = Phase::Done;
                finish_kind(inst, world);
            } else if world.time() - at > inst.timeout_s {
                let pos = world.cavs()[inst.vehicle].state.pose.pos();
                let t = world.time();
                if let Some(cav) = world.cav_mut(inst.vehicle) {
                    cav.criteria.add(InfractionKind::ScenarioTimeout, t, pos, None);
                }
                inst.phase = Phase::Done;
                finish_kind(inst, world);
            }
        }
        Phase::Done => tick_kind(inst, world),
    }
}

fn fire_kind(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    match inst.spec {
        ScenarioSpec::PedestrianEmerge(_) | ScenarioSpec::CyclistEmerge(_) => emerge::fire(inst, world),
        ScenarioSpec::OccludedJunction(_) | ScenarioSpec::TurningVehicle(_) => junction::fire(inst, world),
        ScenarioSpec::LeadBrake(_) => lead::fire(inst, world),
        ScenarioSpec::ObstacleInLane(_) => {}
    }
}

fn tick_kind(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    match inst.spec {
        ScenarioSpec::LeadBrake(_) => lead::tick(inst, world),
        ScenarioSpec::OccludedJunction(_) | ScenarioSpec::TurningVehicle(_) if inst.phase != Phase::Done => {
            junction::sync(inst, world)
        }
        _ => {}
    }
}

fn finish_kind(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    // Hazards that are over are no longer threats a privileged driver must anticipate.
    for &a in &inst.actors {
        match a {
            ActorRef::Walker(w) => {
                if let Some(w) = world.walker_mut(w as usize) {
                    w.threat = None;
                }
            }
            ActorRef::Vehicle(v) => {
                if let Some(v) = world.vehicle_mut(v as usize) {
                    v.threat = None;
                }
            }
            _ => {}
        }
    }
}

/// Where on a route a scenario sits: the point, the heading, the road lane, and
/// how far the road extends to either side of the route there.
#[derive(Clone, Copy, Debug)]
pub struct Site {
    pub pos: Vec2,
    pub heading: f64,
    pub lane: LaneId,
    /// Unit vector to the right of the direction of travel.
    pub right: Vec2,
    /// Distance from the route point to the kerb on the right and on the left.
    pub kerb_right: f64,
    pub kerb_left: f64,
}

/// The site at route arc length `at_m` of vehicle `v`'s route; it must lie on a road, clear of junctions.
pub(crate) fn site(world: &dyn Stage, v: usize, at_m: f64) -> Result<Site, String> {
    let route = &world.cavs()[v].route;
    if !(at_m.is_finite() && at_m > 0.0 && at_m < route.len()) {
        return Err(format!("at_m = {at_m} is not on the route (0 to {:.1} m)", route.len()));
    }
    let map = &world.map();
    let piece = route.piece_at(at_m);
    let lane = &map.lanes[piece.lane];
    let LaneKind::Road { road, .. } = lane.kind else {
        return Err(format!("at_m = {at_m} lies inside a junction; place it on a road"));
    };
    let lane_s = piece.lane_s0 + (at_m - piece.s0);
    if lane_s < 6.0 || lane_s > lane.path.len() - 6.0 {
        return Err(format!("at_m = {at_m} is too close to a junction (keep 6 m clear)"));
    }
    let pos = route.path.point_at(at_m);
    let heading = route.path.heading_at(at_m);
    let right = Vec2::new(heading.sin(), -heading.cos());
    let area = map.roads[road].area;
    let extent = |n: Vec2| -> f64 {
        if n.x > 0.5 {
            area.max[0] - pos.x
        } else if n.x < -0.5 {
            pos.x - area.min[0]
        } else if n.y > 0.5 {
            area.max[1] - pos.y
        } else {
            pos.y - area.min[1]
        }
    };
    Ok(Site { pos, heading, lane: piece.lane, right, kerb_right: extent(right), kerb_left: extent(-right) })
}
