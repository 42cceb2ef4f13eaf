//! Everything that moves: connected vehicles, background traffic, pedestrians
//! and cyclists; plus the per-tick [`ObjectState`] snapshot drivers perceive.

pub mod cav;
pub mod traffic;
pub mod vehicle;
pub mod walker;

pub use vehicle::{Control, VehicleParams, VehicleState};

use serde::{Deserialize, Serialize};

use crate::geom::{Pose2, Vec2};
use crate::map::LaneId;

/// Names one actor or static object of the world; stored in rapier's collider user data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ActorRef {
    /// Connected vehicle `i` (V0, V1, ...).
    Cav(u32),
    /// Background or scenario vehicle.
    Vehicle(u32),
    /// Pedestrian or cyclist.
    Walker(u32),
    /// Building, prop or scenario obstacle.
    Static(u32),
}

impl ActorRef {
    pub fn encode(self) -> u128 {
        let (tag, i) = match self {
            ActorRef::Cav(i) => (1u128, i),
            ActorRef::Vehicle(i) => (2, i),
            ActorRef::Walker(i) => (3, i),
            ActorRef::Static(i) => (4, i),
        };
        (tag << 32) | i as u128
    }
    pub fn decode(v: u128) -> Option<ActorRef> {
        let i = (v & 0xffff_ffff) as u32;
        match v >> 32 {
            1 => Some(ActorRef::Cav(i)),
            2 => Some(ActorRef::Vehicle(i)),
            3 => Some(ActorRef::Walker(i)),
            4 => Some(ActorRef::Static(i)),
            _ => None,
        }
    }
}

/// What kind of thing an object is, as sensors classify it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorClass {
    Vehicle,
    Pedestrian,
    Cyclist,
    Static,
}

/// One object as the world knows it at a tick: what privileged drivers see,
/// and what sensor-based drivers see of the objects their rays hit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectState {
    pub id: ActorRef,
    pub class: ActorClass,
    pub pose: Pose2,
    pub velocity: [f64; 2],
    /// Length (along heading) and width.
    pub size: [f64; 2],
    /// Lane and arc length, for vehicles that follow lanes.
    pub lane: Option<(LaneId, f64)>,
    /// The junction connector the vehicle will take next (its turn signal).
    pub intent: Option<LaneId>,
    /// Parked or broken down: hazard lights on, will not move.
    pub hazard_lights: bool,
    /// Since when the vehicle has been stopped at a stop line (all-way-stop queueing).
    pub waiting_since: Option<f64>,
    /// Ground truth only a privileged driver may use: this actor is a scripted
    /// hazard that will cross the road here (world point) when triggered.
    pub threat: Option<[f64; 2]>,
    /// Pedestrians and cyclists: how far from the nearest carriageway (a road's area
    /// between junctions) they are, m, 0 on it, to 0.1 m and at most
    /// [`KERB_RANGE_M`]; `None` for vehicles. What a perception stack with the map reports
    /// of a detection, the same from any viewpoint: "standing at the kerb" is read from it.
    #[serde(default)]
    pub kerb_m: Option<f64>,
}

/// How far from a carriageway [`ObjectState::kerb_m`] still measures.
pub const KERB_RANGE_M: f64 = 25.0;

/// [`ObjectState::kerb_m`] of a walker at `p` on `map`.
pub fn kerb_distance(map: &crate::map::Map, p: Vec2) -> f64 {
    let d = map.roads.iter().map(|r| r.area.distance(p)).fold(KERB_RANGE_M, f64::min);
    (d * 10.0).round() / 10.0
}

impl ObjectState {
    pub fn pos(&self) -> Vec2 {
        self.pose.pos()
    }
    pub fn vel(&self) -> Vec2 {
        Vec2::new(self.velocity[0], self.velocity[1])
    }
    pub fn speed(&self) -> f64 {
        self.vel().norm()
    }
    /// Radius of the smallest disc around the centre covering the footprint.
    pub fn radius(&self) -> f64 {
        0.5 * self.size[0].hypot(self.size[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actor_refs_round_trip_through_user_data() {
        for a in [ActorRef::Cav(0), ActorRef::Vehicle(59), ActorRef::Walker(7), ActorRef::Static(1234)] {
            assert_eq!(ActorRef::decode(a.encode()), Some(a));
        }
        assert_eq!(ActorRef::decode(0), None);
    }
}
