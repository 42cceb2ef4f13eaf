//! Background (and scenario) vehicles: follow lanes with pure pursuit, keep
//! distance with IDM, change lanes with MOBIL, obey lights and stop signs,
//! yield at junctions and to pedestrians in their path.

use rand::RngExt;
use rapier2d::prelude::ColliderHandle;

use super::vehicle::{Control, VehicleParams, VehicleState, lookahead, pedals_for, pure_pursuit};
use super::{ActorClass, ActorRef, ObjectState};
use crate::geom::Vec2;
use crate::map::{JunctionControl, LaneId, LaneKind, Map, Turn};
use crate::rules::{self, Idm, LaneIndex, Mobil, StopRule};

/// Lateral acceleration allowed in turns, m/s².
pub const TURN_LAT_ACCEL: f64 = 2.5;
/// Speed below which a vehicle counts as stopped at a stop sign.
pub const STOPPED_MPS: f64 = 0.1;

/// How a vehicle behaves beyond plain lane following.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Behavior {
    /// Obeys lights, stop signs and junction priority.
    pub obey_rules: bool,
    /// Brakes for connected vehicles and pedestrians in its path.
    pub yields: bool,
    /// Stands still until released (scenario actors before their trigger).
    pub hold: bool,
    /// Parked or broken down: never moves, hazard lights on.
    pub parked: bool,
    /// Brakes as hard as it can (scenario: leading vehicle braking hard).
    pub emergency_brake: bool,
    /// Overrides the desired speed.
    pub speed: Option<f64>,
    /// Always takes this turn at junctions.
    pub turn: Option<Turn>,
}

impl Behavior {
    pub const BACKGROUND: Behavior = Behavior {
        obey_rules: true,
        yields: true,
        hold: false,
        parked: false,
        emergency_brake: false,
        speed: None,
        turn: None,
    };
}

/// A lane change in progress between two parallel lanes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaneChange {
    pub from: LaneId,
    pub to: LaneId,
    pub start_t: f64,
    pub duration_s: f64,
}

impl LaneChange {
    /// Lateral progress in [0, 1] at time `t` (smoothstep).
    pub fn weight(&self, t: f64) -> f64 {
        let u = ((t - self.start_t) / self.duration_s).clamp(0.0, 1.0);
        u * u * (3.0 - 2.0 * u)
    }
}

#[derive(Clone, Debug)]
pub struct TrafficVehicle {
    pub id: u32,
    pub state: VehicleState,
    pub params: VehicleParams,
    pub lane: LaneId,
    /// Arc length of the centre on `lane`.
    pub s: f64,
    /// The connector it will take at the end of its road lane.
    pub next: Option<LaneId>,
    pub change: Option<LaneChange>,
    pub desired_speed: f64,
    pub last_change_t: f64,
    /// When it came to rest at a stop sign's line.
    pub waiting_since: Option<f64>,
    /// It has served its stop at the current stop line.
    pub stop_served: bool,
    /// It decided to enter the junction at the end of its lane.
    pub committed: bool,
    pub behavior: Behavior,
    /// Since when it has been nearly stopped (to unstick gridlocks).
    pub slow_since: Option<f64>,
    /// Ground truth for privileged drivers: where this scripted hazard will cross a route.
    pub threat: Option<[f64; 2]>,
    /// What limited its speed at the last decision, and who (for debugging and rendering).
    pub reason: &'static str,
    pub blocker: Option<ActorRef>,
    pub collider: ColliderHandle,
}

/// What a vehicle needs to know of the world to drive.
pub struct TrafficView<'a> {
    pub map: &'a Map,
    pub time: f64,
    pub objects: &'a [ObjectState],
    pub index: &'a LaneIndex,
}

impl TrafficVehicle {
    pub fn actor(&self) -> ActorRef {
        ActorRef::Vehicle(self.id)
    }

    /// Picks the connector to take at the end of the current road lane.
    pub fn choose_next(&mut self, map: &Map, rng: &mut impl RngExt) {
        let lane = &map.lanes[self.lane];
        if lane.is_junction() {
            self.next = None;
            return;
        }
        let options: Vec<LaneId> = match self.behavior.turn {
            Some(t) => lane.next.iter().copied().filter(|&c| map.lanes[c].turn() == Some(t)).collect(),
            None => lane.next.clone(),
        };
        let options = if options.is_empty() { lane.next.clone() } else { options };
        self.next = if options.is_empty() { None } else { Some(options[rng.random_range(0..options.len())]) };
    }

    /// The lanes ahead: (lane, arc length on it where the look-ahead starts, distance from our centre to that point).
    fn lanes_ahead(&self, map: &Map, horizon: f64) -> Vec<(LaneId, f64, f64)> {
        let mut out = vec![(self.lane, self.s, 0.0)];
        let mut dist = map.lanes[self.lane].path.len() - self.s;
        let mut lane = self.lane;
        while dist < horizon && out.len() < 4 {
            let l = &map.lanes[lane];
            let next = if l.is_junction() { l.next.first().copied() } else { self.next.filter(|_| lane == self.lane) };
            let Some(n) = next else { break };
            out.push((n, 0.0, dist));
            dist += map.lanes[n].path.len();
            lane = n;
        }
        out
    }

    /// The point `ahead` metres further along our path (blending a lane change).
    fn target_point(&self, map: &Map, t: f64, ahead: f64) -> Vec2 {
        let along = |lane: LaneId, s: f64| -> Vec2 {
            let mut lane = lane;
            let mut s = s;
            for _ in 0..3 {
                let l = &map.lanes[lane];
                if s <= l.path.len() {
                    return l.path.point_at(s);
                }
                let next = if l.is_junction() { l.next.first().copied() } else { self.next };
                match next {
                    Some(n) if lane == self.lane || l.is_junction() => {
                        s -= l.path.len();
                        lane = n;
                    }
                    _ => return l.path.point_at(s),
                }
            }
            map.lanes[lane].path.point_at(s)
        };
        match self.change {
            Some(c) => {
                let w = c.weight(t + ahead / self.state.speed.max(2.0));
                let a = map.lanes[c.from].path.point_at(self.s + ahead);
                let b = map.lanes[c.to].path.point_at(self.s + ahead);
                a * (1.0 - w) + b * w
            }
            None => along(self.lane, self.s + ahead),
        }
    }

    /// The desired acceleration and updates to the junction decision: free driving at the
    /// desired speed (slowed for turns ahead), limited by leaders, walkers in the path, the
    /// junction ahead and scripted braking; the most restrictive gives the reason.
    fn longitudinal(&mut self, view: &TrafficView) -> f64 {
        let idm = Idm::DEFAULT;
        let v = self.state.speed;
        let ahead = self.lanes_ahead(view.map, 60.0);
        let v0 = self.turn_speed(view.map, &ahead);
        let mut acc = Limited { acc: idm.free(v, v0), reason: "free" };
        self.follow_leaders(view, &ahead, v0, &mut acc);
        if self.behavior.yields {
            self.yield_to_walkers(view, &ahead, v0, &mut acc);
        }
        self.approach_junction(view, v0, &mut acc);
        if self.behavior.emergency_brake || self.behavior.hold || self.behavior.parked {
            acc.limit(-self.params.max_brake, "scripted");
        }
        self.reason = acc.reason;
        acc.acc
    }

    /// The desired speed, slowed for turns within 25 m on the lanes ahead.
    fn turn_speed(&self, map: &Map, ahead: &[(LaneId, f64, f64)]) -> f64 {
        let mut v0 = self.behavior.speed.unwrap_or(self.desired_speed);
        for &(lane, _, dist) in ahead {
            if let Some(turn) = map.lanes[lane].turn() {
                if turn != Turn::Straight && dist < 25.0 {
                    let p = &map.lanes[lane].path;
                    let k = p.curvature_at(p.len() / 2.0, 2.0).abs().max(1e-3);
                    v0 = v0.min((TURN_LAT_ACCEL / k).sqrt().max(3.0));
                }
            }
        }
        v0
    }

    /// Leaders on our lanes (and on the target lane of a lane change).
    fn follow_leaders(&self, view: &TrafficView, ahead: &[(LaneId, f64, f64)], v0: f64, acc: &mut Limited) {
        let idm = Idm::DEFAULT;
        let (v, me, half) = (self.state.speed, self.actor(), 0.5 * self.params.length);
        let mut lanes: Vec<(LaneId, f64, f64, bool)> = ahead.iter().map(|&(l, s, d)| (l, s, d, true)).collect();
        if let Some(c) = self.change {
            let other = if self.lane == c.to { c.from } else { c.to };
            lanes.insert(1, (other, self.s, 0.0, false));
        }
        for &(lane, from_s, dist, on_path) in &lanes {
            let leader = view.index.on(lane).iter().find(|o| o.who != me && o.s > from_s && (self.behavior.yields || !matches!(o.who, ActorRef::Cav(_))));
            if let Some(o) = leader {
                let obj = &view.objects[o.object];
                let gap = (o.s - from_s) + dist - half - 0.5 * o.length;
                let s0 = if obj.hazard_lights { 2.0 } else { idm.s0 };
                acc.limit(idm.follow(v, v0, gap, obj.speed(), s0), "leader");
                if on_path {
                    break;
                }
            }
        }
    }

    /// Pedestrians and cyclists in (or stepping into) our path within 30 m; the one that
    /// binds becomes the blocker.
    fn yield_to_walkers(&mut self, view: &TrafficView, ahead: &[(LaneId, f64, f64)], v0: f64, acc: &mut Limited) {
        let idm = Idm::DEFAULT;
        let map = view.map;
        let (v, half) = (self.state.speed, 0.5 * self.params.length);
        let lim_base = 0.5 * self.params.width + 0.4;
        for o in view.objects.iter().filter(|o| matches!(o.class, ActorClass::Pedestrian | ActorClass::Cyclist)) {
            if (o.pos() - self.state.pose.pos()).norm_squared() > 30.0 * 30.0 {
                continue;
            }
            // Someone standing on the sidewalk is no obstacle; someone on the road, or walking onto it, is.
            let on_road = map.on_carriageway(o.pos());
            if !on_road && o.speed() < 0.2 {
                continue;
            }
            let lim = lim_base + 0.5 * o.size[1];
            for &(lane, from_s, dist) in ahead {
                if dist > 30.0 {
                    break;
                }
                let p = &map.lanes[lane].path;
                let hi = (from_s + 30.0 - dist).min(p.len());
                let now = p.project_window(o.pos(), from_s, hi);
                let soon = p.project_window(o.pos() + o.vel() * 1.5, from_s, hi);
                let within = |pr: &crate::geom::Projection| pr.lateral.abs() < lim && pr.s >= from_s && pr.s <= hi;
                let hit = if on_road && within(&now) {
                    Some(now.s)
                } else if within(&soon) && soon.lateral.abs() < now.lateral.abs() {
                    Some(soon.s)
                } else {
                    None
                };
                if let Some(s) = hit {
                    let gap = s - from_s + dist - half - o.radius();
                    let a = idm.follow(v, v0, gap.max(0.1), 0.0, 2.0);
                    if a < acc.acc {
                        self.blocker = Some(o.id);
                    }
                    acc.limit(a, "walker");
                    break;
                }
            }
        }
    }

    /// The junction at the end of the road lane: commit to entering, or stop at the line.
    fn approach_junction(&mut self, view: &TrafficView, v0: f64, acc: &mut Limited) {
        let idm = Idm::DEFAULT;
        let lane = &view.map.lanes[self.lane];
        if lane.is_junction() {
            return;
        }
        let (Some(app), Some(next)) = (lane.approach, self.next) else { return };
        let stop_dist = lane.path.len() - self.s - 0.5 * self.params.length;
        if stop_dist < 40.0 && !self.committed && self.behavior.obey_rules {
            if self.may_enter(view, app.control, next, stop_dist) {
                self.committed = true;
            } else {
                acc.limit(idm.follow(self.state.speed, v0, stop_dist.max(0.05), 0.0, 0.5), "junction");
            }
        }
    }

    fn may_enter(&mut self, view: &TrafficView, control: JunctionControl, next: LaneId, stop_dist: f64) -> bool {
        let map = view.map;
        let me = self.actor();
        let v = self.state.speed;
        // Once close to the line at speed, a decision to go is final.
        let exit_ok = rules::exit_clear(map, view.index, next, me, self.params.length);
        match control {
            JunctionControl::None => {
                // Priority road: turning left still yields to oncoming traffic.
                if map.lanes[next].turn() == Some(Turn::Left) {
                    let wait = rules::oncoming_conflict(map, view.index, view.objects, next, me, view.time)
                        || rules::conflict_busy(map, view.index, view.objects, next, me);
                    if wait {
                        return false;
                    }
                    if stop_dist > 25.0 {
                        return false;
                    }
                }
                exit_ok
            }
            JunctionControl::Signal => {
                if stop_dist > 25.0 {
                    return false;
                }
                let rule = rules::signal_rule(map, self.lane, view.time, v, stop_dist, Idm::DEFAULT.b_comfort * 0.8);
                if rule == StopRule::StopAtLine {
                    return false;
                }
                if !exit_ok {
                    return false;
                }
                if map.lanes[next].turn() == Some(Turn::Left) {
                    return !rules::oncoming_conflict(map, view.index, view.objects, next, me, view.time)
                        && !rules::conflict_busy(map, view.index, view.objects, next, me);
                }
                !rules::conflict_busy(map, view.index, view.objects, next, me) || stop_dist < 1.0 && v > 3.0
            }
            JunctionControl::Stop => {
                if !self.stop_served {
                    if stop_dist < rules::AT_STOP_LINE_M && v < STOPPED_MPS {
                        self.waiting_since.get_or_insert(view.time);
                    }
                    let Some(since) = self.waiting_since else { return false };
                    if view.time - since < 1.0 {
                        return false;
                    }
                    let node = map.lanes[self.lane].approach.map_or(0, |a| a.node);
                    if !rules::stop_turn(map, view.index, view.objects, node, next, since, me) {
                        return false;
                    }
                }
                if exit_ok && !rules::conflict_busy(map, view.index, view.objects, next, me) {
                    self.stop_served = true;
                    true
                } else {
                    false
                }
            }
        }
    }

    /// MOBIL: change to a neighbouring lane when it pays off and is safe.
    fn consider_lane_change(&mut self, view: &TrafficView) {
        let map = view.map;
        let lane = &map.lanes[self.lane];
        if self.change.is_some() || lane.is_junction() || self.behavior.hold || self.behavior.parked {
            return;
        }
        let mobil = Mobil::DEFAULT;
        if view.time - self.last_change_t < mobil.min_interval_s.max(4.0) {
            return;
        }
        let len = lane.path.len();
        if self.s < 5.0 || self.s > len - 30.0 || self.state.speed < 1.0 && !self.blocked_by_parked(view) {
            return;
        }
        let idm = Idm::DEFAULT;
        let me = self.actor();
        let v = self.state.speed;
        let v0 = self.behavior.speed.unwrap_or(self.desired_speed);
        let half = 0.5 * self.params.length;
        let accel_behind = |lane: LaneId| -> f64 {
            match view.index.ahead(lane, self.s, me) {
                Some(o) => {
                    let obj = &view.objects[o.object];
                    idm.follow(v, v0, o.s - self.s - half - 0.5 * o.length, if obj.hazard_lights { 0.0 } else { o.speed }, idm.s0)
                }
                None => idm.free(v, v0),
            }
        };
        let current = accel_behind(self.lane);
        let mut best: Option<(LaneId, f64)> = None;
        for cand in [lane.left, lane.right].into_iter().flatten() {
            // Safety: the new follower must not brake harder than allowed.
            if let Some(f) = view.index.behind(cand, self.s, me) {
                let gap = self.s - f.s - half - 0.5 * f.length;
                if gap < 2.0 {
                    continue;
                }
                let a_f = idm.follow(f.speed, 8.0, gap, v, idm.s0);
                if a_f < -mobil.max_imposed_braking {
                    continue;
                }
            }
            if let Some(a) = view.index.ahead(cand, self.s, me) {
                if a.s - self.s - half - 0.5 * a.length < 2.0 {
                    continue;
                }
            }
            let gain = accel_behind(cand) - current;
            if gain > mobil.min_gain && best.is_none_or(|(_, g)| gain > g) {
                best = Some((cand, gain));
            }
        }
        if let Some((to, _)) = best {
            self.change = Some(LaneChange { from: self.lane, to, start_t: view.time, duration_s: 3.0 });
            self.last_change_t = view.time;
        }
    }

    fn blocked_by_parked(&self, view: &TrafficView) -> bool {
        view.index
            .ahead(self.lane, self.s, self.actor())
            .is_some_and(|o| view.objects[o.object].hazard_lights && o.s - self.s < 25.0)
    }

    /// One control decision.
    pub fn drive(&mut self, view: &TrafficView) -> Control {
        if self.behavior.parked {
            return Control::STOP;
        }
        self.consider_lane_change(view);
        let acc = self.longitudinal(view);
        let ld = lookahead(self.state.speed);
        let target = self.target_point(view.map, view.time, ld);
        let steer = pure_pursuit(&self.state, &self.params, target);
        let (throttle, brake) = pedals_for(&self.state, &self.params, acc);
        Control { steer, throttle, brake }
    }

    /// Re-localises on the lane graph after moving; returns true when it is on a new road lane
    /// (entered one, or switched lanes in a lane change), so the caller picks the next connector.
    pub fn relocalize(&mut self, map: &Map, t: f64) -> bool {
        let mut entered_road = false;
        if let Some(c) = self.change {
            if c.weight(t) >= 0.5 && self.lane == c.from {
                // Parallel road lanes share their arc-length parameterisation.
                self.lane = c.to;
                entered_road = true;
            }
            if t - c.start_t >= c.duration_s {
                self.change = None;
            }
        }
        let p = self.state.pose.pos();
        let proj = map.lanes[self.lane].path.project_window(p, self.s - 2.0, self.s + 6.0);
        self.s = proj.s;
        let len = map.lanes[self.lane].path.len();
        if self.s >= len {
            let l = &map.lanes[self.lane];
            let next = match l.kind {
                LaneKind::Junction { to, .. } => Some(to),
                LaneKind::Road { .. } => self.next,
            };
            if let Some(n) = next {
                self.s -= len;
                let was_junction = l.is_junction();
                self.lane = n;
                self.change = None;
                if was_junction {
                    entered_road = true;
                    self.committed = false;
                    self.stop_served = false;
                    self.waiting_since = None;
                }
                let proj = map.lanes[n].path.project_window(p, 0.0, 8.0);
                self.s = proj.s.max(0.0);
            }
        }
        entered_road
    }

    /// The state others perceive.
    pub fn object(&self, map: &Map) -> ObjectState {
        ObjectState {
            id: self.actor(),
            class: ActorClass::Vehicle,
            pose: self.state.pose,
            velocity: [self.state.velocity().x, self.state.velocity().y],
            size: [self.params.length, self.params.width],
            lane: Some((self.lane, self.s)),
            intent: self.next.or_else(|| map.lanes[self.lane].is_junction().then_some(self.lane)),
            hazard_lights: self.behavior.parked,
            waiting_since: self.waiting_since.filter(|_| !self.stop_served),
            threat: self.threat,
            kerb_m: None,
        }
    }

    /// The second lane a vehicle occupies during a lane change.
    pub fn second_lane(&self) -> Option<(LaneId, f64)> {
        self.change.map(|c| (if self.lane == c.to { c.from } else { c.to }, self.s))
    }
}

/// An acceleration limited by several rules, with the reason of the most restrictive.
struct Limited {
    acc: f64,
    reason: &'static str,
}

impl Limited {
    fn limit(&mut self, a: f64, why: &'static str) {
        if a < self.acc {
            self.acc = a;
            self.reason = why;
        }
    }
}

