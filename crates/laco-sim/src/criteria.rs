//! Infraction detection and termination rules for one connected vehicle
//! (the paper's protocol, supplementary "Metric Description").
//!
//! - collisions by class, once per contact (the same actor again within 5 s does not count);
//! - red light: the vehicle's centre crosses the stop line of a lane whose light is red (once per light);
//! - stop sign: leaving a sign's zone (the last 4 m before the line) across the line without having
//!   dropped below 0.1 m/s in it (once per sign);
//! - scenario timeout: added by the scenario that timed out;
//! - failure to yield to an emergency vehicle: emergency vehicles are not modelled, so it never fires;
//! - lane departure: share of distance driven outside the route's lanes (reported, not penalised);
//! - termination: route deviation, blocked, route timeout, completion (communication timeout and agent
//!   crashes are decided by the runtime).

use serde::Serialize;

use crate::actors::{ActorClass, ActorRef};
use crate::geom::Vec2;
use crate::map::{JunctionControl, LaneId, LightState, Map};
use crate::route::Route;
use crate::scoring::{EpisodeSummary, InfractionKind, Infractions, ScoringProtocol, Termination};

/// Distance before a stop line inside which a vehicle must have stopped (CARLA: 4 m).
pub const STOP_ZONE_M: f64 = 4.0;
/// Speed a vehicle must drop below inside the stop zone (CARLA RunningStopTest).
pub const STOP_SPEED_MPS: f64 = 0.1;
/// A repeated contact with the same actor within this time is the same collision.
pub const COLLISION_DEDUP_S: f64 = 5.0;
/// The route counts as completed this close to its end.
pub const COMPLETION_MARGIN_M: f64 = 1.0;

/// One recorded infraction.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct InfractionEvent {
    pub kind: InfractionKind,
    pub time_s: f64,
    pub position: [f64; 2],
    pub other: Option<ActorRef>,
}

/// Per-vehicle bookkeeping of progress, infractions and termination.
#[derive(Clone, Debug)]
pub struct Criteria {
    pub traversed: f64,
    pub infractions: Infractions,
    pub events: Vec<InfractionEvent>,
    pub termination: Option<Termination>,
    pub end_time: Option<f64>,
    overlapping: Vec<ActorRef>,
    last_contact: Vec<(ActorRef, f64)>,
    lights_run: Vec<LaneId>,
    stop_zone: Option<(LaneId, f64)>,
    stops_judged: Vec<LaneId>,
    driven: f64,
    outside: f64,
    slow_since: Option<f64>,
    route_lanes: Vec<LaneId>,
    timeout_s: f64,
    protocol: ScoringProtocol,
}

impl Criteria {
    pub fn new(map: &Map, route: &Route, protocol: ScoringProtocol) -> Self {
        // Route lanes and their same-direction neighbours count as "on the route".
        let mut route_lanes = Vec::new();
        for p in &route.pieces {
            let mut l = Some(p.lane);
            while let Some(x) = l {
                route_lanes.push(x);
                l = map.lanes[x].left;
            }
            let mut r = map.lanes[p.lane].right;
            while let Some(x) = r {
                route_lanes.push(x);
                r = map.lanes[x].right;
            }
        }
        route_lanes.sort_unstable();
        route_lanes.dedup();
        Self {
            traversed: 0.0,
            infractions: Infractions::default(),
            events: Vec::new(),
            termination: None,
            end_time: None,
            overlapping: Vec::new(),
            last_contact: Vec::new(),
            lights_run: Vec::new(),
            stop_zone: None,
            stops_judged: Vec::new(),
            driven: 0.0,
            outside: 0.0,
            slow_since: None,
            route_lanes,
            timeout_s: protocol.route_timeout_s(route.len()),
            protocol,
        }
    }

    pub fn is_done(&self) -> bool {
        self.termination.is_some()
    }

    pub fn add(&mut self, kind: InfractionKind, time_s: f64, position: Vec2, other: Option<ActorRef>) {
        self.infractions.add(kind);
        self.events.push(InfractionEvent { kind, time_s, position: [position.x, position.y], other });
    }

    /// New contacts this step; returns the actors newly collided with.
    pub fn collisions(&mut self, now: &[(ActorRef, ActorClass)], t: f64, pos: Vec2) -> Vec<ActorRef> {
        let mut hit = Vec::new();
        for &(who, class) in now {
            if self.overlapping.contains(&who) {
                continue;
            }
            let recent = self.last_contact.iter().any(|&(w, tt)| w == who && t - tt < COLLISION_DEDUP_S);
            self.last_contact.retain(|&(w, _)| w != who);
            self.last_contact.push((who, t));
            if recent {
                continue;
            }
            let kind = match class {
                ActorClass::Pedestrian => InfractionKind::CollisionPedestrian,
                ActorClass::Vehicle | ActorClass::Cyclist => InfractionKind::CollisionVehicle,
                ActorClass::Static => InfractionKind::CollisionStatic,
            };
            self.add(kind, t, pos, Some(who));
            hit.push(who);
        }
        self.overlapping = now.iter().map(|&(w, _)| w).collect();
        hit
    }

    /// Traffic-light and stop-sign rules for a move from `prev` to `pos` during a step ending at `t`.
    pub fn traffic_rules(&mut self, map: &Map, prev: Vec2, pos: Vec2, speed: f64, t: f64) {
        let Some(lane) = map.road_lane_at(prev) else {
            self.stop_zone = None;
            return;
        };
        let l = &map.lanes[lane];
        let Some(app) = l.approach else { return };
        let len = l.path.len();
        let s_prev = l.path.project(prev).s;
        let s_now = l.path.project(pos).s;
        let crossed = s_prev < len && s_now >= len;
        match app.control {
            JunctionControl::Signal => {
                if crossed && map.light_for(lane, t) == Some(LightState::Red) && !self.lights_run.contains(&lane) {
                    self.lights_run.push(lane);
                    self.add(InfractionKind::RedLight, t, pos, None);
                }
            }
            JunctionControl::Stop => {
                let in_zone = s_now >= len - STOP_ZONE_M && s_now < len;
                if in_zone || (s_prev >= len - STOP_ZONE_M && s_prev < len) {
                    let m = self.stop_zone.filter(|z| z.0 == lane).map_or(f64::INFINITY, |z| z.1);
                    self.stop_zone = Some((lane, m.min(speed)));
                }
                if crossed {
                    let min_speed = self.stop_zone.filter(|z| z.0 == lane).map_or(speed, |z| z.1);
                    if min_speed > STOP_SPEED_MPS && !self.stops_judged.contains(&lane) {
                        self.add(InfractionKind::StopSign, t, pos, None);
                    }
                    self.stops_judged.push(lane);
                    self.stop_zone = None;
                }
            }
            JunctionControl::None => {}
        }
    }

    /// Distance driven and whether it was inside the route's lanes.
    pub fn lane_keeping(&mut self, map: &Map, route: &Route, pos: Vec2, ds: f64) {
        self.driven += ds;
        let inside = match map.road_lane_at(pos) {
            Some(l) => self.route_lanes.binary_search(&l).is_ok(),
            None => {
                map.junction_containing(pos).is_some()
                    && route.path.project_window(pos, self.traversed - 10.0, self.traversed + 30.0).distance < map.lane_width
            }
        };
        if !inside {
            self.outside += ds;
        }
    }

    /// Progress along the route and the termination rules.
    pub fn progress(&mut self, route: &Route, pos: Vec2, speed: f64, t: f64) {
        if self.is_done() {
            return;
        }
        let near = route.path.project_window(pos, self.traversed - 5.0, self.traversed + 12.0);
        if near.distance < 4.0 && near.s > self.traversed {
            self.traversed = near.s.min(route.len());
        }
        let deviation = if near.distance < self.protocol.deviation_m { near.distance } else { route.path.project(pos).distance };
        if speed < self.protocol.blocked_speed_mps {
            self.slow_since.get_or_insert(t);
        } else {
            self.slow_since = None;
        }
        let termination = if self.traversed >= route.len() - COMPLETION_MARGIN_M {
            Some(Termination::Completed)
        } else if deviation > self.protocol.deviation_m {
            Some(Termination::RouteDeviation)
        } else if self.slow_since.is_some_and(|s0| t - s0 > self.protocol.blocked_s) {
            Some(Termination::Blocked)
        } else if t > self.timeout_s {
            Some(Termination::RouteTimeout)
        } else {
            None
        };
        if termination.is_some() {
            self.end(termination, t);
        }
    }

    /// Ends the route (the runtime also uses this for communication timeouts and crashes).
    pub fn end(&mut self, termination: Option<Termination>, t: f64) {
        if self.termination.is_none() {
            self.termination = termination;
            self.end_time = Some(t);
        }
    }

    pub fn outside_route_lanes_pct(&self) -> f64 {
        if self.driven > 0.0 { (100.0 * self.outside / self.driven).clamp(0.0, 100.0) } else { 0.0 }
    }

    pub fn route_timeout_s(&self) -> f64 {
        self.timeout_s
    }

    /// The summary scored by [`ScoringProtocol::score`].
    pub fn summary(&self, route: &Route, pos: Vec2) -> EpisodeSummary {
        EpisodeSummary {
            route_length_m: route.len(),
            traversed_m: self.traversed,
            distance_to_target_m: (pos - route.target()).norm(),
            infractions: self.infractions.clone(),
            termination: self.termination.unwrap_or(Termination::RouteTimeout),
            outside_route_lanes_pct: self.outside_route_lanes_pct(),
            min_speed_ratios: Vec::new(),
        }
    }
}
