//! Expert drivers: rule-based route followers that drive through the same
//! control interface as the agents.
//!
//! - [`DriverKind::Privileged`] sees the ground truth: every actor, every
//!   light, and the scripted intent of scenario hazards. It is the teacher and
//!   the upper bound.
//! - [`DriverKind::Sensor`] runs the same logic on what its own rig detects
//!   (kept for a short while after it was last seen), and on the lights it can
//!   see. It is the non-collaborative reference. Objects delivered by other
//!   vehicles (perception sharing) can be added to what it knows.
//!
//! The logic: pure pursuit on the route; a target speed limited by curvature;
//! IDM behind the nearest object in the path corridor; stop for objects
//! predicted to enter the corridor when the ego gets there; obey lights and
//! stop signs with junction priority; slow past pedestrians standing at the
//! kerb; change lanes around broken-down vehicles.

use serde::{Deserialize, Serialize};

pub use crate::driver::{Driver, DriverInput};
use crate::actors::vehicle::{lookahead, pedals_for, pure_pursuit};
use crate::actors::{ActorClass, ActorRef, Control, ObjectState, VehicleParams, VehicleState};
use crate::geom::{Vec2, dir};
use crate::map::{JunctionControl, LaneKind, LightState, Map, Turn};
use crate::observation::Observation;
use crate::route::Route;
use crate::rules::{self, Idm, LaneIndex, arrival_time};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriverKind {
    Privileged,
    Sensor,
    /// The trained driving model (built outside this crate, see `laco-agent`): it sees
    /// what a sensor driver sees.
    Model,
}

impl DriverKind {
    /// Whether drivers of this kind are given the ground truth (else their own sensor frame).
    pub fn privileged(self) -> bool {
        self == DriverKind::Privileged
    }
}

impl std::str::FromStr for DriverKind {
    type Err = crate::error::DriverError;
    fn from_str(s: &str) -> Result<Self, crate::error::DriverError> {
        match s {
            "privileged" => Ok(DriverKind::Privileged),
            "sensor" => Ok(DriverKind::Sensor),
            "model" => Ok(DriverKind::Model),
            other => Err(crate::error::DriverError(format!("unknown driver `{other}` (expected privileged, sensor or model)"))),
        }
    }
}

/// Tunable constants of the expert.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertParams {
    pub cruise_mps: f64,
    pub lat_accel: f64,
    /// Deceleration used to plan speed caps, m/s².
    pub plan_decel: f64,
    /// Extra half-width of the path corridor, m.
    pub corridor_margin: f64,
    /// How long the sensor driver remembers a moving object it no longer sees, s.
    pub memory_s: f64,
    /// ... and one that stood still when last seen.
    pub still_memory_s: f64,
    /// Prediction horizon for objects entering the corridor, s.
    pub horizon_s: f64,
    /// A walker this close to the carriageway (centre to kerb), standing, may step out.
    pub kerb_band_m: f64,
    /// Speed when passing a pedestrian standing at the kerb.
    pub kerb_pass_mps: f64,
}

impl Default for ExpertParams {
    fn default() -> Self {
        Self {
            cruise_mps: 8.0,
            lat_accel: 2.5,
            plan_decel: 3.0,
            corridor_margin: 0.35,
            memory_s: 2.0,
            still_memory_s: 30.0,
            horizon_s: 4.0,
            kerb_band_m: 1.6,
            kerb_pass_mps: 2.0,
        }
    }
}

/// A remembered object and when it was last seen.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Track {
    state: ObjectState,
    seen_at: f64,
    accel: f64,
}

/// What a sensor driver remembers of the objects it saw: each one's last state, when it was
/// seen, and its smoothed acceleration along its heading. The expert keeps one, and so can
/// a learned driver's features (laco-agent's `EgoMemory`), so both see the same objects.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ObjectMemory {
    tracks: Vec<Track>,
}

impl ObjectMemory {
    /// Takes in what is known at time `t` (except `me` and what lies beyond 80 m of `ego`),
    /// then forgets what was not seen for `memory_s` (`still_memory_s` for what stands still,
    /// since it is still there).
    pub fn observe(&mut self, fresh: impl IntoIterator<Item = ObjectState>, me: ActorRef, ego: Vec2, t: f64, memory_s: f64, still_memory_s: f64) {
        let dt = 0.1;
        for o in fresh {
            if o.id == me || (o.pos() - ego).norm() > 80.0 {
                continue;
            }
            match self.tracks.iter_mut().find(|tr| tr.state.id == o.id) {
                Some(tr) => {
                    let heading = dir(o.pose.yaw);
                    let a = ((o.vel() - tr.state.vel()).dot(&heading) / (t - tr.seen_at).max(dt)).clamp(-8.0, 4.0);
                    tr.accel = 0.5 * tr.accel + 0.5 * a;
                    tr.state = o;
                    tr.seen_at = t;
                }
                None => self.tracks.push(Track { state: o, seen_at: t, accel: 0.0 }),
            }
        }
        self.tracks.retain(|tr| t - tr.seen_at <= if tr.state.speed() < 0.3 { still_memory_s } else { memory_s } + 1e-9);
        self.tracks.sort_by_key(|tr| tr.state.id);
    }

    /// Every remembered object at time `t`, in id order; one not seen since is moved on at
    /// its last velocity.
    pub fn objects(&self, t: f64) -> Vec<ObjectState> {
        self.tracks
            .iter()
            .map(|tr| {
                let mut o = tr.state;
                let age = t - tr.seen_at;
                if age > 0.0 {
                    let p = o.pos() + o.vel() * age;
                    o.pose.x = p.x;
                    o.pose.y = p.y;
                }
                o
            })
            .collect()
    }

    /// The smoothed acceleration of `id` along its heading (0 when it is not remembered).
    pub fn accel(&self, id: ActorRef) -> f64 {
        self.tracks.iter().find(|tr| tr.state.id == id).map_or(0.0, |tr| tr.accel)
    }
}

/// A shift into the neighbouring lane `lane` around a blocked one: the weight ramps up
/// between `s0` and `s1`, holds until `s2`, ramps down by `s3`. The shift is the distance
/// from the route to that lane, so where the route moves into that lane itself (a lane
/// change for a turn) the shift fades out by itself.
#[derive(Clone, Copy, Debug)]
struct Overtake {
    lane: usize,
    s: [f64; 4],
}

impl Overtake {
    fn weight(&self, s: f64) -> f64 {
        let smooth = |u: f64| {
            let u = u.clamp(0.0, 1.0);
            u * u * (3.0 - 2.0 * u)
        };
        if s < self.s[0] || s > self.s[3] {
            0.0
        } else if s < self.s[1] {
            smooth((s - self.s[0]) / (self.s[1] - self.s[0]))
        } else if s <= self.s[2] {
            1.0
        } else {
            1.0 - smooth((s - self.s[2]) / (self.s[3] - self.s[2]))
        }
    }

    /// Lateral offset (left positive) from the route at `s`.
    fn at(&self, s: f64, route: &Route, map: &Map) -> f64 {
        let w = self.weight(s);
        if w == 0.0 {
            return 0.0;
        }
        let pr = map.lanes[self.lane].path.project(route.path.point_at(s));
        -pr.lateral * w
    }
}

/// The expert's state across ticks.
#[derive(Clone, Debug)]
pub struct Expert {
    pub kind: DriverKind,
    pub params: ExpertParams,
    vehicle: VehicleParams,
    tracks: ObjectMemory,
    /// Stop-sign lines already served (route arc lengths).
    stops_served: Vec<f64>,
    stopped_since: Option<f64>,
    light_memory: Option<(LightState, f64, f64)>,
    overtake: Option<Overtake>,
    s: f64,
    /// Time of the observation being handled.
    now: f64,
    /// Last reason the expert limited its speed (for debugging and rendering).
    pub reason: &'static str,
    /// What the last decision was made of (the driving model's training labels).
    pub trace: PlanTrace,
}

/// The parts of one expert decision, in the form a learned driver can reproduce. The
/// expert's binding IDM term is `idm.follow(v, v_des, gap, lead_mps, s0)` with an `s0`
/// that depends on what it follows (2 m behind a leader, 0.2–0.5 m at lines and waits);
/// `stop_m = gap - s0` removes that dependence, so a follower can use one standstill
/// distance: `acc = min(idm.free(v, v_des), idm.follow(v, v_des, stop_m + 0.4, lead_mps, 0.5))`
/// (the follow term only when `stop_m` is some; at rest 0.1 m short of the point), as
/// laco-agent's `control_for` does, steering by pure pursuit towards the route point one
/// lookahead ahead, shifted left by `shift_m`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PlanTrace {
    /// The acceleration decided, m/s².
    pub acc: f64,
    /// Desired free speed: cruise capped by curvature, kerb caution and anticipation, m/s.
    pub v_des: f64,
    /// Where the front bumper must come to rest behind the binding obstacle, stop line or
    /// wait point, metres ahead (the IDM gap less its standstill distance).
    pub stop_m: Option<f64>,
    /// Speed of what is followed (0 for lines and waits), m/s.
    pub lead_mps: f64,
    /// Lateral shift of the pursuit point (left positive), m: overtaking.
    pub shift_m: f64,
    /// Whether caution lowered `v_des` by more than [`CAUTION_MPS`] below the route's own
    /// speed (cruise capped by curvature): a walker standing at the kerb ahead, or for the
    /// privileged expert a scripted hazard it anticipates. Such decisions are rare in any
    /// rollout, and a learned driver that misses them drives into the walker who steps out.
    pub cautious: bool,
}

/// The standstill distance kept behind `o` when it is followed in the corridor: room to
/// pull out around something that will not move (9 m), 4 m behind a vehicle, 2 m behind
/// anything else.
pub fn standstill_behind(o: &ObjectState) -> f64 {
    if o.hazard_lights || o.class == ActorClass::Static {
        9.0
    } else if o.class == ActorClass::Vehicle {
        4.0
    } else {
        2.0
    }
}

/// A stop line is followed as an obstacle this far before it, keeping [`LINE_S0_M`].
pub const LINE_GAP_M: f64 = 0.6;
/// The standstill distance kept at a stop line's obstacle.
pub const LINE_S0_M: f64 = 0.2;

/// Whether a yellow light binds: at `v` m/s, with the front bumper `front_m` short of the
/// line, the vehicle can still stop there braking at 4 m/s² (with 0.5 m to spare). If not,
/// the expert goes on.
pub fn yellow_stops(v: f64, front_m: f64) -> bool {
    v * v / (2.0 * 4.0) <= front_m - 0.5
}

/// Where the front bumper comes to rest ([`PlanTrace::stop_m`]) for a stop line
/// `front_m` ahead of it.
pub fn line_stop_point(front_m: f64) -> f64 {
    (front_m - LINE_GAP_M).max(0.02) - LINE_S0_M
}

/// A walker at the kerb is passed slowly when it lies this far ahead along the route, m, ...
pub const KERB_AHEAD_M: f64 = 30.0;
/// ... within this distance of the route's centre line, m, ...
pub const KERB_LATERAL_M: f64 = 12.0;
/// ... and moves no faster than this, m/s (it stands: it may step out).
pub const KERB_STANDING_MPS: f64 = 0.6;

/// The speed cap for passing a walker standing at the kerb whose position lies `front_m`
/// ahead of the front bumper along the route: slow enough to stop 3 m short of it should
/// it step out, and at least [`ExpertParams::kerb_pass_mps`].
pub fn kerb_cap(front_m: f64, p: &ExpertParams) -> f64 {
    let d = (front_m - 3.0).max(0.0);
    (p.kerb_pass_mps.powi(2) + 2.0 * p.plan_decel * d).sqrt()
}

/// How far below the route's speed (m/s) caution must lower `v_des` to count as
/// [`PlanTrace::cautious`].
pub const CAUTION_MPS: f64 = 0.5;

impl Expert {
    pub fn new(kind: DriverKind) -> Self {
        Self {
            kind,
            params: ExpertParams::default(),
            vehicle: VehicleParams::CAR,
            tracks: ObjectMemory::default(),
            stops_served: Vec::new(),
            stopped_since: None,
            light_memory: None,
            overtake: None,
            s: 0.0,
            now: 0.0,
            reason: "start",
            trace: PlanTrace::default(),
        }
    }

    /// Updates the object memory from this tick's knowledge.
    fn perceive(&mut self, input: &DriverInput, me: ActorRef) -> Vec<ObjectState> {
        let t = input.obs.time_s;
        let fresh: Vec<ObjectState> = match (self.kind, input.truth) {
            (DriverKind::Privileged, Some(truth)) => truth.to_vec(),
            _ => input.obs.sensor.detections.iter().chain(input.shared).copied().collect(),
        };
        // Something standing still is remembered longer than something moving (it is still there).
        let (memory, still_memory) =
            if self.kind == DriverKind::Privileged { (0.0, 0.0) } else { (self.params.memory_s, self.params.still_memory_s) };
        self.tracks.observe(fresh, me, input.obs.pose.pos(), t, memory, still_memory);
        // Extrapolate what is remembered but not seen now.
        self.tracks.objects(t)
    }

    fn light_state(&mut self, input: &DriverInput, stop_lane: usize) -> Option<LightState> {
        let t = input.obs.time_s;
        match self.kind {
            DriverKind::Privileged => input.map.light_for(stop_lane, t),
            DriverKind::Sensor | DriverKind::Model => {
                if let Some(l) = input.obs.sensor.light {
                    self.light_memory = Some((l.state, t, l.distance_m));
                    return Some(l.state);
                }
                // A light seen a moment ago is assumed unchanged.
                match self.light_memory {
                    Some((state, at, _)) if t - at < 1.5 => Some(state),
                    _ => None,
                }
            }
        }
    }

    /// One control decision, in stages: where the vehicle is ([`Expert::situation`]), what it
    /// perceives, then each rule that may lower the planned acceleration (objects in or
    /// entering the corridor, kerb walkers, scripted threats for the privileged expert, the
    /// next stop line, a left turn's gap), the overtaking plan, and the control.
    pub fn drive(&mut self, input: &DriverInput) -> Control {
        let at = self.situation(input);
        let objects = self.perceive(input, at.me);
        let mut plan = Plan { acc: at.idm.free(at.v, at.v_cap), reason: "cruise", v_des: at.v_cap, stop: None };
        let nearest = self.follow_objects(&at, &objects, &mut plan);
        kerb_caution(&at, &objects, &mut plan);
        if self.kind == DriverKind::Privileged {
            anticipate_threats(&at, &objects, &mut plan);
        }
        let index = LaneIndex::build(at.map, &objects, |_| None);
        self.junction_control(&at, input, &objects, &index, &mut plan);
        left_turn_yield(&at, &objects, &index, &mut plan);
        self.update_overtake(&at, nearest, &objects);
        self.control(&at, &plan)
    }

    /// Where the vehicle stands at this observation: its route position (tracked, so loops in
    /// the route cannot confuse it) and its cruise speed capped for the curvature ahead.
    fn situation<'a>(&mut self, input: &DriverInput<'a>) -> Situation<'a> {
        let obs = input.obs;
        let route = input.route;
        let p = self.params;
        self.now = obs.time_s;
        let pr = route.path.project_window(obs.pose.pos(), self.s.max(obs.route_s) - 5.0, self.s.max(obs.route_s) + 10.0);
        self.s = pr.s.max(0.0);
        let half_len = 0.5 * self.vehicle.length;
        let mut v_cap = p.cruise_mps.min(input.map.speed_limit);
        let mut x = 0.0;
        while x < 40.0 {
            let k = route.path.curvature_at(self.s + x, 2.0).abs();
            if k > 1e-3 {
                let vk = (p.lat_accel / k).sqrt();
                v_cap = v_cap.min((vk * vk + 2.0 * p.plan_decel * (x - half_len).max(0.0)).sqrt());
            }
            x += 2.0;
        }
        Situation {
            obs,
            map: input.map,
            route,
            me: ActorRef::Cav(obs.vehicle),
            p,
            idm: Idm::DEFAULT,
            half_len,
            half_w: 0.5 * self.vehicle.width,
            v: obs.speed,
            t: obs.time_s,
            s: self.s,
            overtake: self.overtake,
            v_cap,
        }
    }

    /// Objects in the corridor are followed; moving ones predicted to enter it when we get
    /// there are waited for. Returns the nearest one in the corridor and whether it stands
    /// for good (an overtaking candidate).
    fn follow_objects(&self, at: &Situation, objects: &[ObjectState], plan: &mut Plan) -> Option<(f64, ObjectState, bool)> {
        let (s, v, p) = (at.s, at.v, &at.p);
        let corridor = |o: &ObjectState| at.half_w + 0.5 * o.size[1].min(o.size[0]) + p.corridor_margin;
        let offset = |x: f64| at.offset(x);
        let mut nearest: Option<(f64, ObjectState, bool)> = None;
        for o in objects {
            let rel = o.pos() - at.obs.pose.pos();
            if rel.norm() > 60.0 {
                continue;
            }
            let on = at.route.path.project_window(o.pos(), s - 3.0, s + 50.0);
            let lat = on.lateral - at.offset(on.s);
            let reach = 0.5 * o.size[0].max(o.size[1]);
            if lat.abs() < corridor(o) && on.s > s - at.half_len && on.s < s + 50.0 {
                let gap = on.s - s - at.half_len - reach;
                if on.s - s < -0.5 && gap < -at.half_len {
                    continue;
                }
                let heading = at.route.path.heading_at(on.s);
                let v_along = o.vel().dot(&dir(heading)).max(0.0);
                plan.follow(&at.idm, v, at.v_cap, gap, v_along, standstill_behind(o), "leader");
                let stands = o.speed() < 0.3 && (o.hazard_lights || o.class == ActorClass::Static);
                if nearest.is_none_or(|(g, _, _)| gap < g) {
                    nearest = Some((gap, *o, stands));
                }
                continue;
            }
            if o.speed() < 0.3 {
                continue;
            }
            if let Some((s_c, t_in, t_out)) = self.predict_entry(at.route, s, o, &offset, corridor(o), at.map) {
                let d_front = s_c - s - at.half_len - reach;
                let t_front = arrival_time(d_front, v);
                let t_rear = arrival_time(d_front + 2.0 * at.half_len + 2.0 * reach, v);
                // Once past the point where it could stop short, clearing the path beats stopping in it.
                let stop_gap = at.junction_stop(s_c).unwrap_or(d_front - 1.5);
                if t_front < t_out + 0.8 && t_rear > t_in - 0.8 && stop_gap > 0.0 {
                    plan.follow(&at.idm, v, at.v_cap, stop_gap, 0.0, 0.5, "crossing");
                }
            }
        }
        nearest
    }

    /// Junction control at the next stop line: a light that is not green (or a yellow it
    /// cannot clear), a stop sign not yet served (stopped for 1 s, then priority, a busy
    /// conflict zone, a blocked exit).
    fn junction_control(&mut self, at: &Situation, input: &DriverInput, objects: &[ObjectState], index: &LaneIndex, plan: &mut Plan) {
        let (s, v, t, map) = (at.s, at.v, at.t, at.map);
        let Some(stop) = at.route.next_stop(s + at.half_len - 0.5).copied() else { return };
        let d = stop.s - s - at.half_len;
        let connector = at.route.next_junction(stop.s).map(|j| j.connector);
        if !(d < 50.0) {
            return;
        }
        let stop_at_line = |plan: &mut Plan, why| plan.follow(&at.idm, v, at.v_cap, (d - LINE_GAP_M).max(0.02), 0.0, LINE_S0_M, why);
        match stop.control {
            JunctionControl::Signal => {
                let go = match self.light_state(input, stop.lane) {
                    Some(LightState::Green) => true,
                    Some(LightState::Yellow) => !yellow_stops(v, d),
                    Some(LightState::Red) => false,
                    // Not seen yet: approach ready to stop.
                    None => false,
                };
                if !go {
                    stop_at_line(plan, "light");
                }
            }
            JunctionControl::Stop => {
                if self.stops_served.iter().any(|&x| (x - stop.s).abs() < 0.5) {
                    return;
                }
                // The same notion of "stopped at the line" as the world's queueing
                // (first come, first served needs everyone to agree on who came first).
                if d < crate::rules::AT_STOP_LINE_M && v < crate::actors::traffic::STOPPED_MPS {
                    self.stopped_since.get_or_insert(t);
                }
                let ready = self.stopped_since.is_some_and(|t0| t - t0 >= 1.0);
                let since = self.stopped_since.unwrap_or(t);
                let me = at.me;
                let wait = match connector {
                    _ if !ready => Some("stop_sign"),
                    Some(c) if !rules::stop_turn(map, index, objects, stop.node, c, since, me) => Some("stop_priority"),
                    Some(c) if rules::conflict_busy(map, index, objects, c, me) => Some("stop_busy"),
                    Some(c) if !rules::exit_clear(map, index, c, me, self.vehicle.length) => Some("stop_exit"),
                    _ => None,
                };
                match wait {
                    None => {
                        self.stops_served.push(stop.s);
                        self.stopped_since = None;
                    }
                    Some(why) => stop_at_line(plan, why),
                }
            }
            JunctionControl::None => {}
        }
    }

    /// Around a broken-down vehicle or obstacle in the lane: plan a shift into the
    /// neighbouring lane when one stands within 35 m; drop the plan once past it.
    fn update_overtake(&mut self, at: &Situation, nearest: Option<(f64, ObjectState, bool)>, objects: &[ObjectState]) {
        if let Some((gap, o, true)) = nearest {
            if self.overtake.is_none() && gap < 35.0 {
                if let Some(plan) = self.plan_overtake(at.map, at.route, at.s, &o, objects) {
                    self.overtake = Some(plan);
                }
            }
        }
        if self.overtake.is_some_and(|o| at.s > o.s[3]) {
            self.overtake = None;
        }
    }

    /// Steering (pure pursuit of the route, shifted by the overtaking plan) and pedals for the
    /// planned acceleration; keeps the plan's trace.
    fn control(&mut self, at: &Situation, plan: &Plan) -> Control {
        let (route, map, v) = (at.route, at.map, at.v);
        let state = VehicleState { pose: at.obs.pose, speed: at.obs.speed, steer: at.obs.steer };
        let x = at.s + lookahead(v);
        let h = route.path.heading_at(x);
        let shift = self.overtake.map_or(0.0, |o| o.at(x, route, map));
        let target = route.path.point_at(x) + Vec2::new(-h.sin(), h.cos()) * shift;
        let steer = pure_pursuit(&state, &self.vehicle, target);
        let (throttle, brake) = pedals_for(&state, &self.vehicle, plan.acc);
        self.reason = plan.reason;
        self.trace = PlanTrace {
            acc: plan.acc,
            v_des: plan.v_des,
            stop_m: plan.stop.map(|(_, m, _)| m),
            lead_mps: plan.stop.map_or(0.0, |(_, _, l)| l),
            shift_m: shift,
            cautious: plan.v_des < at.v_cap - CAUTION_MPS,
        };
        let brake = if v < 0.05 && plan.acc < 0.0 { 1.0 } else { brake };
        Control { steer, throttle, brake }
    }

    /// When (and where along the route) a moving object enters the corridor within the horizon.
    /// Returns (route arc length, time in, time out).
    fn predict_entry(
        &self,
        route: &Route,
        s: f64,
        o: &ObjectState,
        offset: &dyn Fn(f64) -> f64,
        half_width: f64,
        map: &Map,
    ) -> Option<(f64, f64, f64)> {
        // Speeding up is extrapolated; slowing down is not (it may not slow down to a stop).
        let accel = self.tracks.accel(o.id).max(0.0);
        let path = predicted_path(o, map, self.kind == DriverKind::Privileged);
        // A privileged driver knows a scripted hazard will not stop.
        let stops_within = if o.threat.is_some() { None } else { will_stop_at_line(o, map, self.now) };
        let mut entry: Option<(f64, f64)> = None;
        let step = 0.2;
        let mut tt = step;
        let mut dist = 0.0;
        let mut speed = o.speed();
        while tt <= self.params.horizon_s + 1e-9 {
            speed = (speed + accel * step).clamp(0.0, 15.0);
            dist += speed * step;
            if stops_within.is_some_and(|d| dist > d) {
                break;
            }
            let q = path(dist);
            let on = route.path.project_window(q, s, s + 45.0);
            let inside = (on.lateral - offset(on.s)).abs() < half_width && on.s > s && on.s < s + 45.0;
            match (inside, entry) {
                (true, None) => entry = Some((on.s, tt)),
                (false, Some((sc, tin))) => return Some((sc, tin, tt)),
                _ => {}
            }
            tt += step;
        }
        entry.map(|(sc, tin)| (sc, tin, tt + 1.0))
    }

    fn plan_overtake(&self, map: &Map, route: &Route, s: f64, o: &ObjectState, objects: &[ObjectState]) -> Option<Overtake> {
        let on = route.path.project(o.pos());
        let lane = route.lane_at(on.s);
        let l = &map.lanes[lane];
        let LaneKind::Road { .. } = l.kind else { return None };
        // Prefer the lane towards the centre line, as when overtaking.
        let side = l.left.or(l.right)?;
        // Fully in the other lane a few metres before the obstacle's rear; the shift takes
        // 14 m when there is room, no less than 7 m.
        let reach = 0.5 * o.size[0];
        let half_len = 0.5 * self.vehicle.length;
        let s1 = on.s - reach - half_len - 2.0;
        let s0 = (s1 - 14.0).max(s + 1.0);
        if s1 - s0 < 7.0 {
            return None;
        }
        let s2 = on.s + reach + half_len + 3.0;
        let s3 = s2 + 14.0;
        // Must be back in lane before the next junction.
        if route.next_junction(s).is_some_and(|j| j.s_in < s3 + 3.0) {
            return None;
        }
        // The neighbouring lane must be free from behind us to just past the obstacle.
        let beyond = on.s - s + reach + 8.0;
        let free = objects.iter().all(|x| {
            if x.id == o.id || x.class != ActorClass::Vehicle {
                return true;
            }
            match x.lane {
                Some((xl, xs)) if xl == side => {
                    let my = map.lanes[side].path.project(route.path.point_at(s)).s;
                    let ahead = xs - my;
                    !(-25.0..=beyond).contains(&ahead) || (ahead > 0.0 && x.speed() > 6.0)
                }
                _ => true,
            }
        });
        free.then_some(Overtake { lane: side, s: [s0, s1, s2, s3] })
    }
}

impl Driver for Expert {
    fn drive(&mut self, input: &DriverInput) -> Control {
        Expert::drive(self, input)
    }

    fn reason(&self) -> &str {
        self.reason
    }

    fn decision(&self) -> Option<crate::driver::Decision> {
        let t = &self.trace;
        Some(crate::driver::Decision { v_des: t.v_des, stop_m: t.stop_m, lead_mps: t.lead_mps, shift_m: t.shift_m })
    }
}

/// What one decision of the expert knows: its inputs, its vehicle's geometry, where it is
/// on its route, and the overtaking plan it had when the decision started.
struct Situation<'a> {
    obs: &'a Observation,
    map: &'a Map,
    route: &'a Route,
    me: ActorRef,
    p: ExpertParams,
    idm: Idm,
    half_len: f64,
    half_w: f64,
    /// Own speed, m/s, and the observation's time, s.
    v: f64,
    t: f64,
    /// Route arc length reached.
    s: f64,
    overtake: Option<Overtake>,
    /// Cruise speed, capped for the curvature ahead.
    v_cap: f64,
}

impl Situation<'_> {
    /// The overtaking plan's lateral shift at route arc length `x`.
    fn offset(&self, x: f64) -> f64 {
        self.overtake.map_or(0.0, |o| o.at(x, self.route, self.map))
    }

    /// A conflict inside the next junction (at arc length `s_c`) is waited for at its stop
    /// line, not in the box (stopping past the line would run a light that turns red
    /// meanwhile): the distance to stop at, if the vehicle has not entered yet.
    fn junction_stop(&self, s_c: f64) -> Option<f64> {
        let j = self.route.next_junction(self.s)?;
        (s_c >= j.s_in - 1.0 && s_c <= j.s_out && self.s + self.half_len < j.s_in).then_some(j.s_in - self.s - self.half_len - 0.6)
    }
}

/// Pedestrians and cyclists standing at the kerb ahead may step out: pass them slowly.
fn kerb_caution(at: &Situation, objects: &[ObjectState], plan: &mut Plan) {
    let (s, map, p) = (at.s, at.map, &at.p);
    for o in objects.iter().filter(|o| matches!(o.class, ActorClass::Pedestrian | ActorClass::Cyclist)) {
        if o.speed() > KERB_STANDING_MPS || map.road_lane_at(o.pos()).is_some() {
            continue;
        }
        let on = at.route.path.project_window(o.pos(), s, s + KERB_AHEAD_M);
        if on.s <= s || on.s >= s + KERB_AHEAD_M || on.lateral.abs() > KERB_LATERAL_M {
            continue;
        }
        let lane = at.route.lane_at(on.s);
        let Some(road) = map.lanes[lane].road() else { continue };
        if map.roads[road].area.distance(o.pos()) < p.kerb_band_m {
            plan.cap(&at.idm, at.v, kerb_cap(on.s - s - at.half_len, p).min(at.v_cap), "kerb");
        }
    }
}

/// The privileged expert's anticipation of scripted hazards (cleared once they are over).
fn anticipate_threats(at: &Situation, objects: &[ObjectState], plan: &mut Plan) {
    let s = at.s;
    for o in objects {
        let Some(tp) = o.threat else { continue };
        let on = at.route.path.project_window(Vec2::new(tp[0], tp[1]), s, s + 40.0);
        if on.distance > 6.0 || on.s <= s - at.half_len || on.s > s + 40.0 {
            continue;
        }
        // Inside the junction already: clear it rather than crawl through the conflict.
        let in_box = at.route.next_junction(s).is_some_and(|j| on.s >= j.s_in - 1.0 && on.s <= j.s_out && s + at.half_len >= j.s_in);
        if in_box {
            continue;
        }
        let d = at.junction_stop(on.s).unwrap_or(on.s - s - at.half_len - 3.0).max(0.0);
        let cap = (9.0 + 2.0 * at.p.plan_decel * d).sqrt();
        plan.cap(&at.idm, at.v, cap.min(at.v_cap), "threat");
    }
}

/// Turning left across oncoming traffic: move into the junction and wait for a gap short
/// of the oncoming lanes (finishing the turn when the light changes, if need be).
fn left_turn_yield(at: &Situation, objects: &[ObjectState], index: &LaneIndex, plan: &mut Plan) {
    let (s, map) = (at.s, at.map);
    let Some(j) = at.route.next_junction(s).copied() else { return };
    if !(j.turn == Turn::Left && j.s_in - s < 30.0) {
        return;
    }
    let control = at.route.stops.iter().find(|st| st.node == j.node).map_or(JunctionControl::None, |st| st.control);
    let gap_needed = match control {
        JunctionControl::Signal | JunctionControl::None => {
            rules::oncoming_conflict(map, index, objects, j.connector, at.me, at.t) || rules::conflict_busy(map, index, objects, j.connector, at.me)
        }
        JunctionControl::Stop => false,
    };
    if gap_needed {
        // Wait inside only if the whole car is then past the stop line (entering on green).
        let along = left_turn_wait_along(map, j.connector);
        let wait = if along >= at.half_len + 1.0 { j.s_in + along - s - at.half_len } else { j.s_in - s - at.half_len - 0.6 };
        if wait > 0.0 {
            plan.follow(&at.idm, at.v, at.v_cap, wait, 0.0, 0.2, "yield");
        }
    }
}

/// The most restrictive acceleration so far and why, with its parts (see [`PlanTrace`]).
struct Plan {
    acc: f64,
    reason: &'static str,
    v_des: f64,
    /// The most restrictive follow term: (its acceleration, stop distance, lead speed).
    stop: Option<(f64, f64, f64)>,
}

impl Plan {
    fn limit(&mut self, a: f64, why: &'static str) {
        if a < self.acc {
            self.acc = a;
            self.reason = why;
        }
    }

    /// A cap on the free speed.
    fn cap(&mut self, idm: &Idm, v: f64, cap: f64, why: &'static str) {
        self.v_des = self.v_des.min(cap);
        self.limit(idm.free(v, cap), why);
    }

    /// IDM behind something `gap` ahead at `v_lead`, keeping `s0`.
    #[allow(clippy::too_many_arguments)]
    fn follow(&mut self, idm: &Idm, v: f64, v0: f64, gap: f64, v_lead: f64, s0: f64, why: &'static str) {
        let a = idm.follow(v, v0, gap, v_lead, s0);
        if self.stop.is_none_or(|(b, _, _)| a < b) {
            self.stop = Some((a, gap - s0, v_lead));
        }
        self.limit(a, why);
    }
}

/// How far along a left-turn connector its front may advance before the first oncoming lane.
fn left_turn_wait_along(map: &Map, connector: usize) -> f64 {
    let ours = &map.lanes[connector];
    let Some(heading) = map.lanes[ours.prev.first().copied().unwrap_or(connector)].heading() else { return 0.0 };
    let mut first = ours.path.len();
    for &c in &ours.conflicts {
        let LaneKind::Junction { from, .. } = map.lanes[c].kind else { continue };
        if map.lanes[from].heading() != Some(heading.opposite()) {
            continue;
        }
        let theirs = &map.lanes[c].path;
        let n = (ours.path.len() / 0.5) as usize;
        if let Some(k) = (0..=n).find(|&k| theirs.project(ours.path.point_at(k as f64 * 0.5)).distance < 0.5 * map.lane_width + 1.2) {
            first = first.min(k as f64 * 0.5);
        }
    }
    (first - 1.0).max(0.0)
}

/// If a vehicle approaches a red light or a stop sign and can still stop comfortably before
/// its line, the distance it has left: it is expected to stop there.
fn will_stop_at_line(o: &ObjectState, map: &Map, t: f64) -> Option<f64> {
    let (lane, s) = o.lane?;
    let l = &map.lanes[lane];
    let app = l.approach?;
    let must_stop = match app.control {
        JunctionControl::Signal => map.light_for(lane, t) != Some(LightState::Green),
        JunctionControl::Stop => o.waiting_since.is_none(),
        JunctionControl::None => false,
    };
    let to_line = l.path.len() - s - 0.5 * o.size[0];
    let v = o.speed();
    (must_stop && to_line > -0.5 && v * v / (2.0 * 5.0) <= to_line + 1.0).then_some(to_line.max(0.0))
}

/// Where an object will be after travelling `dist` metres: along its lanes when it
/// follows lanes (and its intent is known, or it goes straight), straight ahead otherwise.
fn predicted_path<'a>(o: &ObjectState, map: &'a Map, know_intent: bool) -> Box<dyn Fn(f64) -> Vec2 + 'a> {
    let start = o.pos();
    let heading = if o.speed() > 0.1 { o.vel().normalize() } else { dir(o.pose.yaw) };
    let straight = move |d: f64| start + heading * d;
    let Some((lane, s)) = o.lane else { return Box::new(straight) };
    let l = &map.lanes[lane];
    if (l.path.project(start).distance) > 1.5 {
        return Box::new(straight);
    }
    let mut chain: Vec<usize> = vec![lane];
    let next = if l.is_junction() {
        l.next.first().copied()
    } else {
        let intent = if know_intent { o.intent } else { None };
        intent.or_else(|| l.next.iter().copied().find(|&c| map.lanes[c].turn() == Some(Turn::Straight)))
    };
    if let Some(n) = next {
        chain.push(n);
        if let Some(&m) = map.lanes[n].next.first() {
            chain.push(m);
        }
    }
    Box::new(move |d: f64| {
        let mut rest = s + d;
        for (k, &ln) in chain.iter().enumerate() {
            let len = map.lanes[ln].path.len();
            if rest <= len || k + 1 == chain.len() {
                return map.lanes[ln].path.point_at(rest);
            }
            rest -= len;
        }
        straight(d)
    })
}

/// The expert of `kind` for every vehicle. `DriverKind::Model` is not an expert: its
/// factory comes from the crate that holds the model.
pub fn experts(kind: DriverKind) -> impl Fn(usize) -> Result<Box<dyn Driver>, crate::error::DriverError> + Sync {
    move |_| match kind {
        DriverKind::Privileged | DriverKind::Sensor => Ok(Box::new(Expert::new(kind)) as Box<dyn Driver>),
        DriverKind::Model => Err(crate::error::DriverError("the model driver needs a model: build it with laco-agent's driver factory".into())),
    }
}
