//! Traffic rules and car-following models shared by background traffic and
//! the expert drivers: IDM, MOBIL, and who may enter a junction when.
//!
//! Everything here works on a list of [`ObjectState`]s, so a privileged driver
//! passes the ground truth and a sensor driver passes what it perceives.

use crate::actors::{ActorClass, ActorRef, ObjectState};
use crate::map::{JunctionControl, JunctionKind, LaneId, LaneKind, LightState, Map, Turn};

/// A vehicle whose front is this close to a stop-sign line (and stopped) queues there.
pub const AT_STOP_LINE_M: f64 = 3.0;

/// IDM parameters (highway-env `behavior.py`, reference-facts.md).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Idm {
    pub a_max: f64,
    pub b_comfort: f64,
    /// Minimum bumper-to-bumper gap to a vehicle.
    pub s0: f64,
    pub headway_s: f64,
    pub delta: f64,
}

impl Idm {
    pub const DEFAULT: Idm = Idm { a_max: 3.0, b_comfort: 5.0, s0: 5.0, headway_s: 1.5, delta: 4.0 };

    /// Acceleration on a free road towards `v0`.
    pub fn free(&self, v: f64, v0: f64) -> f64 {
        if v0 <= 0.01 {
            return -self.b_comfort;
        }
        self.a_max * (1.0 - (v / v0).powf(self.delta))
    }

    /// Acceleration behind an obstacle `gap` metres ahead moving at `v_lead`, keeping at least `s0`.
    pub fn follow(&self, v: f64, v0: f64, gap: f64, v_lead: f64, s0: f64) -> f64 {
        let dv = v - v_lead;
        let s_star = s0 + (v * self.headway_s + v * dv / (2.0 * (self.a_max * self.b_comfort).sqrt())).max(0.0);
        let gap = gap.max(0.05);
        self.free(v, v0) - self.a_max * (s_star / gap).powi(2)
    }
}

/// MOBIL lane-change parameters (highway-env, reference-facts.md).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mobil {
    pub politeness: f64,
    pub min_gain: f64,
    pub max_imposed_braking: f64,
    pub min_interval_s: f64,
}

impl Mobil {
    pub const DEFAULT: Mobil = Mobil { politeness: 0.0, min_gain: 0.2, max_imposed_braking: 2.0, min_interval_s: 1.0 };
}

/// Time to cover `d` metres from speed `v`, accelerating at 2 m/s² up to 8 m/s when slower.
pub fn arrival_time(d: f64, v: f64) -> f64 {
    if d <= 0.0 {
        return 0.0;
    }
    let a = 2.0;
    let vmax = v.max(8.0);
    let t_acc = (vmax - v) / a;
    let d_acc = v * t_acc + 0.5 * a * t_acc * t_acc;
    if d <= d_acc { (-v + (v * v + 2.0 * a * d).sqrt()) / a } else { t_acc + (d - d_acc) / vmax }
}

/// A vehicle registered on a lane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Occupant {
    pub who: ActorRef,
    /// Arc length of its centre on the lane.
    pub s: f64,
    pub speed: f64,
    pub length: f64,
    /// Index into the object list the index was built from.
    pub object: usize,
}

/// Which vehicles are on which lane, sorted by arc length.
#[derive(Clone, Debug, Default)]
pub struct LaneIndex {
    per_lane: Vec<Vec<Occupant>>,
}

impl LaneIndex {
    /// Registers every object with a lane; `second` gives an extra lane (lane changes).
    pub fn build(map: &Map, objects: &[ObjectState], second: impl Fn(usize) -> Option<(LaneId, f64)>) -> Self {
        let mut per_lane = vec![Vec::new(); map.lanes.len()];
        for (k, o) in objects.iter().enumerate() {
            if o.class == ActorClass::Static || o.class == ActorClass::Pedestrian {
                continue;
            }
            let occ = |(_, s): (LaneId, f64)| Occupant { who: o.id, s, speed: o.speed(), length: o.size[0], object: k };
            if let Some(l) = o.lane {
                per_lane[l.0].push(occ(l));
            }
            if let Some(l) = second(k) {
                per_lane[l.0].push(occ(l));
            }
        }
        for v in &mut per_lane {
            v.sort_by(|a, b| a.s.total_cmp(&b.s).then(a.who.cmp(&b.who)));
        }
        Self { per_lane }
    }

    pub fn on(&self, lane: LaneId) -> &[Occupant] {
        self.per_lane.get(lane).map_or(&[], |v| v.as_slice())
    }

    /// The nearest occupant ahead of arc length `s` on `lane` (excluding `me`).
    pub fn ahead(&self, lane: LaneId, s: f64, me: ActorRef) -> Option<&Occupant> {
        self.on(lane).iter().find(|o| o.s > s && o.who != me)
    }

    /// The nearest occupant behind arc length `s` on `lane` (excluding `me`).
    pub fn behind(&self, lane: LaneId, s: f64, me: ActorRef) -> Option<&Occupant> {
        self.on(lane).iter().rev().find(|o| o.s <= s && o.who != me)
    }
}

/// Who else is on a connector conflicting with `connector`, or about to enter one.
pub fn conflict_busy(map: &Map, index: &LaneIndex, objects: &[ObjectState], connector: LaneId, me: ActorRef) -> bool {
    let lane = &map.lanes[connector];
    for &c in &lane.conflicts {
        if index.on(c).iter().any(|o| o.who != me) {
            return true;
        }
        // Vehicles committed to the conflicting connector: at its stop line, moving, intending it.
        let LaneKind::Junction { from, .. } = map.lanes[c].kind else { continue };
        let flen = map.lanes[from].path.len();
        for o in index.on(from) {
            if o.who == me || objects[o.object].intent != Some(c) {
                continue;
            }
            let to_line = flen - o.s - 0.5 * o.length;
            if to_line < 3.0 && o.speed > 0.5 {
                return true;
            }
        }
    }
    false
}

/// For a turn across oncoming traffic at a signal: is a vehicle approaching on a
/// green approach whose path conflicts, close enough that turning now is unsafe?
/// Vehicles whose intent is unknown are assumed to go straight.
pub fn oncoming_conflict(map: &Map, index: &LaneIndex, objects: &[ObjectState], connector: LaneId, me: ActorRef, t: f64) -> bool {
    let lane = &map.lanes[connector];
    for &c in &lane.conflicts {
        let LaneKind::Junction { from, turn, .. } = map.lanes[c].kind else { continue };
        if map.light_for(from, t) == Some(LightState::Red) {
            continue;
        }
        let flen = map.lanes[from].path.len();
        for o in index.on(from) {
            if o.who == me {
                continue;
            }
            let intent = objects[o.object].intent;
            let takes = match intent {
                Some(i) => i == c,
                None => turn == Turn::Straight,
            };
            if !takes {
                continue;
            }
            let to_line = flen - o.s - 0.5 * o.length;
            let time = to_line / o.speed.max(0.5);
            if to_line < 45.0 && (time < 5.0 || o.speed > 2.0) && !(o.speed < 0.3 && to_line > 2.0) {
                return true;
            }
        }
    }
    false
}

/// At a stop sign: may a vehicle that has been waiting since `since` go?
/// First come, first served among stopped vehicles whose connectors conflict; on the
/// minor road of a two-way stop, also wait for major-road traffic to pass.
pub fn stop_turn(map: &Map, index: &LaneIndex, objects: &[ObjectState], node: usize, connector: LaneId, since: f64, me: ActorRef) -> bool {
    if matches!(map.junctions[node].kind, JunctionKind::Priority { .. }) && major_traffic_coming(map, index, objects, connector, me) {
        return false;
    }
    let conflicts = &map.lanes[connector].conflicts;
    for o in objects {
        if o.id == me {
            continue;
        }
        let (Some(w), Some((lane, _))) = (o.waiting_since, o.lane) else { continue };
        if map.lanes[lane].approach.map(|a| a.node) != Some(node) {
            continue;
        }
        let conflicting = match o.intent {
            Some(i) => conflicts.contains(&i),
            None => true,
        };
        if conflicting && (w < since || (w == since && o.id < me)) {
            return false;
        }
    }
    true
}

/// Is a vehicle on a priority (uncontrolled) approach about to use a connector conflicting with ours?
/// Vehicles whose intent is unknown are assumed to conflict.
pub fn major_traffic_coming(map: &Map, index: &LaneIndex, objects: &[ObjectState], connector: LaneId, me: ActorRef) -> bool {
    for &c in &map.lanes[connector].conflicts {
        let LaneKind::Junction { from, .. } = map.lanes[c].kind else { continue };
        if control_at(map, from) != JunctionControl::None {
            continue;
        }
        let flen = map.lanes[from].path.len();
        for o in index.on(from) {
            if o.who == me || objects[o.object].intent.is_some_and(|i| i != c) {
                continue;
            }
            let to_line = flen - o.s - 0.5 * o.length;
            // Gap acceptance: about 4.5 s to the conflict (left turns from a minor road).
            if to_line < 45.0 && o.speed > 0.5 && to_line / o.speed < 4.5 {
                return true;
            }
        }
    }
    false
}

/// Is there room on the lane after `connector` to leave the junction?
pub fn exit_clear(map: &Map, index: &LaneIndex, connector: LaneId, me: ActorRef, length: f64) -> bool {
    let LaneKind::Junction { to, .. } = map.lanes[connector].kind else { return true };
    let room = index
        .on(to)
        .iter()
        .filter(|o| o.who != me)
        .map(|o| o.s - 0.5 * o.length)
        .fold(f64::INFINITY, f64::min);
    // Vehicles already on the connector ahead will take some of that room too.
    let queued: f64 = index.on(connector).iter().filter(|o| o.who != me).map(|o| o.length + 2.0).sum();
    room - queued > length + 2.0
}

/// What a junction's control asks of a vehicle approaching a stop line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopRule {
    Go,
    StopAtLine,
}

/// The signal's verdict for a lane: go on green; on yellow go only if stopping
/// comfortably is no longer possible (`stop_dist` = distance of the front to the line).
pub fn signal_rule(map: &Map, lane: LaneId, t: f64, speed: f64, stop_dist: f64, b_comfort: f64) -> StopRule {
    match map.light_for(lane, t) {
        None | Some(LightState::Green) => StopRule::Go,
        Some(LightState::Yellow) => {
            if speed * speed / (2.0 * b_comfort) > stop_dist { StopRule::Go } else { StopRule::StopAtLine }
        }
        Some(LightState::Red) => StopRule::StopAtLine,
    }
}

/// The control of the junction at the end of a road lane.
pub fn control_at(map: &Map, lane: LaneId) -> JunctionControl {
    map.lanes[lane].approach.map_or(JunctionControl::None, |a| a.control)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_brakes_for_a_close_stopped_leader_and_cruises_on_a_free_road() {
        let idm = Idm::DEFAULT;
        assert!(idm.free(5.0, 8.0) > 0.0);
        assert!(idm.free(8.0, 8.0).abs() < 1e-9);
        assert!(idm.follow(8.0, 8.0, 10.0, 0.0, 5.0) < -5.0);
        assert!(idm.follow(8.0, 8.0, 200.0, 8.0, 5.0) > -0.1);
    }
}
