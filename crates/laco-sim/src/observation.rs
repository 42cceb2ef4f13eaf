//! What a connected vehicle's driver receives each tick: ego state, navigation
//! (route waypoints, command, target point) and its sensor frame.

use serde::{Deserialize, Serialize};

use crate::geom::Pose2;
use crate::map::{JunctionControl, Turn};
use crate::sensors::{self, LightObs, RigSpec, SensorFrame};
use crate::world::World;

/// The navigation command of the next manoeuvre (as in CARLA's high-level commands).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    Follow,
    Left,
    Straight,
    Right,
}

/// Spacing and count of the route waypoints given to the driver.
pub const WAYPOINT_SPACING_M: f64 = 4.0;
pub const WAYPOINTS: usize = 10;
/// The target point lies this far ahead along the route.
pub const TARGET_AHEAD_M: f64 = 30.0;
/// Manoeuvres closer than this become the command.
pub const COMMAND_RANGE_M: f64 = 40.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub vehicle: u32,
    pub tick: u64,
    pub time_s: f64,
    /// World pose (GNSS/IMU).
    pub pose: Pose2,
    pub speed: f64,
    /// Road-wheel angle, rad.
    pub steer: f64,
    /// Route arc length reached (odometry along the route).
    pub route_s: f64,
    pub route_length: f64,
    /// Upcoming route points in the ego frame (x forward, y left), every 4 m.
    pub waypoints: Vec<[f64; 2]>,
    pub command: Command,
    /// Route point 30 m ahead, ego frame.
    pub target: [f64; 2],
    /// Route end, ego frame.
    pub goal: [f64; 2],
    /// Distance along the route to the next stop-sign line, if within 40 m (map knowledge).
    pub stop_sign_m: Option<f64>,
    pub sensor: SensorFrame,
}

impl World {
    /// The observation of connected vehicle `v` with sensor rig `rig`.
    pub fn observe(&self, v: usize, rig: &RigSpec) -> Observation {
        self.observe_with(v, Some(rig))
    }

    /// Navigation and ego state only, no sensor frame (for privileged drivers).
    pub fn observe_nav(&self, v: usize) -> Observation {
        self.observe_with(v, None)
    }

    fn observe_with(&self, v: usize, rig: Option<&RigSpec>) -> Observation {
        let cav = &self.cavs[v];
        let pose = cav.state.pose;
        let route = &cav.route;
        let s = cav.progress();
        let local = |p: crate::geom::Vec2| {
            let l = pose.to_local(p);
            [l.x, l.y]
        };
        let waypoints = (1..=WAYPOINTS)
            .map(|k| local(route.path.point_at((s + k as f64 * WAYPOINT_SPACING_M).min(route.len()))))
            .collect();
        let command = match route.next_junction(s) {
            Some(j) if j.s_in - s < COMMAND_RANGE_M => match j.turn {
                Turn::Left => Command::Left,
                Turn::Right => Command::Right,
                Turn::Straight => Command::Straight,
            },
            _ => Command::Follow,
        };
        let objects = self.objects();
        let sensor = match rig {
            Some(rig) if cav.active() => {
                let mut f = sensors::capture(rig, &pose, &self.physics, Some(cav.collider), objects, |who| self.object_index(who));
                f.light = self.visible_light(v, rig);
                f
            }
            _ => SensorFrame::default(),
        };
        let stop_sign_m = route
            .next_stop(s)
            .filter(|st| st.control == JunctionControl::Stop && st.s - s < COMMAND_RANGE_M)
            .map(|st| st.s - s);
        Observation {
            vehicle: cav.id,
            tick: self.tick,
            time_s: self.time,
            pose,
            speed: cav.state.speed,
            steer: cav.state.steer,
            route_s: s,
            route_length: route.len(),
            waypoints,
            command,
            target: local(route.path.point_at((s + TARGET_AHEAD_M).min(route.len()))),
            goal: local(route.target()),
            stop_sign_m,
            sensor,
        }
    }

    /// The light of the next signalised stop line on the route, if the rig sees it.
    fn visible_light(&self, v: usize, rig: &RigSpec) -> Option<LightObs> {
        let cav = &self.cavs[v];
        let s = cav.progress();
        let stop = cav.route.next_stop(s - 1.0)?;
        if stop.control != JunctionControl::Signal {
            return None;
        }
        let distance_m = stop.s - s;
        let pole = self.map.light_position(stop.lane)?;
        let pose = cav.state.pose;
        let origin = pose.pos() + pose.forward() * rig.mount_forward_m;
        let d = pole - origin;
        if d.norm() > rig.max_range() {
            return None;
        }
        let bearing = crate::geom::wrap_angle(d.y.atan2(d.x) - pose.yaw);
        if !rig.covers(bearing) || !sensors::line_of_sight(&self.physics, origin, pole, Some(cav.collider)) {
            return None;
        }
        Some(LightObs { state: self.map.light_for(stop.lane, self.time)?, distance_m })
    }
}
