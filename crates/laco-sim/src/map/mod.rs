//! The town: a grid of two-way multi-lane roads with junctions, sidewalks,
//! crosswalks, buildings and props, built from a [`MapConfig`].
//!
//! Lanes form one graph: road lanes run between junction boxes, junction lanes
//! (connectors) run through them. Every lane is a [`Path`]; stop lines sit at
//! the end of road lanes that enter a controlled junction.

mod build;
pub mod config;
mod signals;
mod walk;

pub use build::build_map;
pub use config::{Axis, ControlKind, MapConfig, PropKind};
pub use signals::{LightState, SignalPlan};
pub use walk::{WalkEdge, WalkEdgeKind, WalkGraph};

use crate::config::{ConfigDoc, ConfigError};
use crate::geom::{Path, Rect, Vec2, v2};
use serde::{Deserialize, Serialize};

pub type NodeId = usize;
pub type RoadId = usize;
pub type LaneId = usize;
pub type CrosswalkId = usize;

/// The map that ships as the default (`config/maps/town05.toml`).
pub const DEFAULT_MAP_TOML: &str = include_str!("../../../../config/maps/town05.toml");

/// A compass direction: the heading of traffic, or the arm of a junction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Dir {
    North,
    East,
    South,
    West,
}

impl Dir {
    pub const ALL: [Dir; 4] = [Dir::North, Dir::East, Dir::South, Dir::West];
    pub fn index(self) -> usize {
        self as usize
    }
    pub fn unit(self) -> Vec2 {
        match self {
            Dir::North => v2(0.0, 1.0),
            Dir::East => v2(1.0, 0.0),
            Dir::South => v2(0.0, -1.0),
            Dir::West => v2(-1.0, 0.0),
        }
    }
    pub fn yaw(self) -> f64 {
        let u = self.unit();
        u.y.atan2(u.x)
    }
    pub fn opposite(self) -> Dir {
        Dir::ALL[(self.index() + 2) % 4]
    }
    /// Turning right (clockwise).
    pub fn right(self) -> Dir {
        Dir::ALL[(self.index() + 1) % 4]
    }
    pub fn left(self) -> Dir {
        Dir::ALL[(self.index() + 3) % 4]
    }
    pub fn is_vertical(self) -> bool {
        matches!(self, Dir::North | Dir::South)
    }
}

/// A manoeuvre through a junction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Turn {
    Left,
    Straight,
    Right,
}

impl Turn {
    /// The heading after turning from `heading`.
    pub fn apply(self, heading: Dir) -> Dir {
        match self {
            Turn::Left => heading.left(),
            Turn::Straight => heading,
            Turn::Right => heading.right(),
        }
    }
}

/// How an approach (or a junction) is controlled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JunctionControl {
    /// Nothing to obey: a bend, or the major road of a two-way stop.
    None,
    /// Traffic lights, two phases (north–south, east–west).
    Signal,
    /// Stop sign. At an all-way stop, first come first served; on the minor road
    /// of a two-way stop, yield to the major road too.
    Stop,
}

/// How a junction as a whole is controlled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JunctionKind {
    Bend,
    Signal,
    AllWayStop,
    /// Two-way stop; the major road runs north–south (`vertical`) or east–west.
    Priority { major_vertical: bool },
}

/// A grid node: where roads meet.
#[derive(Clone, Debug)]
pub struct Junction {
    pub id: NodeId,
    pub grid: [usize; 2],
    pub center: Vec2,
    /// The junction box (stop line to stop line).
    pub area: Rect,
    /// Road leaving the junction in each direction (indexed by [`Dir::index`]).
    pub arms: [Option<RoadId>; 4],
    pub kind: JunctionKind,
    /// Signal offset in seconds into the cycle.
    pub signal_offset_s: f64,
}

impl Junction {
    pub fn arm_count(&self) -> usize {
        self.arms.iter().filter(|a| a.is_some()).count()
    }

    /// The control an approach coming in on `arm` obeys.
    pub fn control_for(&self, arm: Dir) -> JunctionControl {
        match self.kind {
            JunctionKind::Bend => JunctionControl::None,
            JunctionKind::Signal => JunctionControl::Signal,
            JunctionKind::AllWayStop => JunctionControl::Stop,
            JunctionKind::Priority { major_vertical } => {
                if arm.is_vertical() == major_vertical { JunctionControl::None } else { JunctionControl::Stop }
            }
        }
    }
}

/// A two-way road between two adjacent grid nodes.
#[derive(Clone, Debug)]
pub struct Road {
    pub id: RoadId,
    pub vertical: bool,
    /// Node at the low (south or west) end and at the high end.
    pub nodes: [NodeId; 2],
    pub lanes_per_dir: usize,
    /// Centre line from low end to high end.
    pub center: [Vec2; 2],
    /// Lanes heading towards the high end, inner (next to the centre line) first.
    pub lanes_up: Vec<LaneId>,
    /// Lanes heading towards the low end, inner first.
    pub lanes_down: Vec<LaneId>,
    /// The carriageway between the two junction boxes.
    pub area: Rect,
}

/// Where a road lane ends at a junction's stop line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Approach {
    pub node: NodeId,
    /// The arm of the junction the lane comes in on.
    pub arm: Dir,
    pub control: JunctionControl,
}

#[derive(Clone, Debug)]
pub enum LaneKind {
    Road { road: RoadId, heading: Dir, index: usize },
    Junction { node: NodeId, from: LaneId, to: LaneId, turn: Turn },
}

/// A lane of either kind; junction lanes are connectors through a junction box.
#[derive(Clone, Debug)]
pub struct Lane {
    pub id: LaneId,
    pub kind: LaneKind,
    pub path: Path,
    pub next: Vec<LaneId>,
    pub prev: Vec<LaneId>,
    /// Neighbouring road lane of the same direction, towards the centre line / the kerb.
    pub left: Option<LaneId>,
    pub right: Option<LaneId>,
    pub approach: Option<Approach>,
    /// Junction lanes whose paths cross or merge with this one (junction lanes only).
    pub conflicts: Vec<LaneId>,
    /// Crosswalks this junction lane passes over, with the arc length where it enters each.
    pub crosswalks: Vec<(CrosswalkId, f64)>,
    /// Axis-aligned footprint (road lanes: exact; junction lanes: bounding box).
    pub area: Rect,
}

impl Lane {
    pub fn is_junction(&self) -> bool {
        matches!(self.kind, LaneKind::Junction { .. })
    }
    pub fn heading(&self) -> Option<Dir> {
        match self.kind {
            LaneKind::Road { heading, .. } => Some(heading),
            LaneKind::Junction { .. } => None,
        }
    }
    pub fn road(&self) -> Option<RoadId> {
        match self.kind {
            LaneKind::Road { road, .. } => Some(road),
            LaneKind::Junction { .. } => None,
        }
    }
    pub fn node(&self) -> Option<NodeId> {
        match self.kind {
            LaneKind::Junction { node, .. } => Some(node),
            LaneKind::Road { .. } => None,
        }
    }
    pub fn turn(&self) -> Option<Turn> {
        match self.kind {
            LaneKind::Junction { turn, .. } => Some(turn),
            LaneKind::Road { .. } => None,
        }
    }
}

/// A zebra crossing over one arm of a junction.
#[derive(Clone, Debug)]
pub struct Crosswalk {
    pub id: CrosswalkId,
    pub node: NodeId,
    pub arm: Dir,
    pub area: Rect,
    /// Walk-graph nodes at either end.
    pub ends: [usize; 2],
}

/// The area between roads: sidewalk ring around buildings.
#[derive(Clone, Debug)]
pub struct Block {
    pub area: Rect,
    /// Centre line of the sidewalk ring.
    pub ring: Rect,
}

#[derive(Clone, Debug)]
pub struct Prop {
    pub kind: PropKind,
    pub center: Vec2,
    pub heading: f64,
    /// Length and width.
    pub size: [f64; 2],
}

/// Errors of map construction.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// The built town.
#[derive(Clone, Debug)]
pub struct Map {
    pub name: String,
    pub lane_width: f64,
    pub sidewalk_width: f64,
    pub speed_limit: f64,
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    pub junctions: Vec<Junction>,
    pub roads: Vec<Road>,
    pub lanes: Vec<Lane>,
    pub blocks: Vec<Block>,
    pub crosswalks: Vec<Crosswalk>,
    pub buildings: Vec<Rect>,
    pub props: Vec<Prop>,
    pub signals: SignalPlan,
    pub walk: WalkGraph,
    pub bounds: Rect,
}

impl Map {
    /// Loads and builds a map file; errors name the file, line and field.
    pub fn load(doc: &ConfigDoc) -> Result<Map, MapError> {
        let cfg: MapConfig = doc.parse()?;
        Ok(build_map(&cfg, doc)?)
    }

    /// The map that ships with the project.
    pub fn default_map() -> Result<Map, MapError> {
        Self::load(&ConfigDoc::from_text("config/maps/town05.toml", DEFAULT_MAP_TOML))
    }

    pub fn junction_at(&self, grid: [usize; 2]) -> Option<&Junction> {
        self.junctions.iter().find(|j| j.grid == grid)
    }

    /// The road lane entering junction `node` on `arm` with lane index `index` (0 = inner).
    pub fn approach_lane(&self, node: NodeId, arm: Dir, index: usize) -> Option<LaneId> {
        let road = &self.roads[self.junctions[node].arms[arm.index()]?];
        // Traffic on the arm heading into the junction travels opposite to the arm.
        let lanes = if road.nodes[1] == node { &road.lanes_up } else { &road.lanes_down };
        lanes.get(index).copied()
    }

    /// The road lane leaving junction `node` on `arm` with lane index `index`.
    pub fn exit_lane(&self, node: NodeId, arm: Dir, index: usize) -> Option<LaneId> {
        let road = &self.roads[self.junctions[node].arms[arm.index()]?];
        let lanes = if road.nodes[0] == node { &road.lanes_up } else { &road.lanes_down };
        lanes.get(index).copied()
    }

    /// The road lane whose footprint contains `p`, if any.
    pub fn road_lane_at(&self, p: Vec2) -> Option<LaneId> {
        for road in &self.roads {
            if !road.area.contains(p) {
                continue;
            }
            for &l in road.lanes_up.iter().chain(&road.lanes_down) {
                if self.lanes[l].area.contains(p) {
                    return Some(l);
                }
            }
        }
        None
    }

    /// The junction whose box contains `p`, if any.
    pub fn junction_containing(&self, p: Vec2) -> Option<NodeId> {
        self.junctions.iter().find(|j| j.area.contains(p)).map(|j| j.id)
    }

    /// Whether `p` lies on the carriageway: a road, or the cross of roads inside a junction box.
    pub fn on_carriageway(&self, p: Vec2) -> bool {
        if self.roads.iter().any(|r| r.area.contains(p)) {
            return true;
        }
        self.junctions.iter().any(|j| {
            if !j.area.contains(p) {
                return false;
            }
            let half = |vertical: bool| {
                j.arms.iter().flatten().filter(|&&r| self.roads[r].vertical == vertical).map(|&r| self.roads[r].lanes_per_dir).max().unwrap_or(0) as f64
                    * self.lane_width
            };
            (p.x - j.center.x).abs() <= half(true) || (p.y - j.center.y).abs() <= half(false)
        })
    }

    /// Whether `p` lies on a sidewalk (the ring band of any block).
    pub fn on_sidewalk(&self, p: Vec2) -> bool {
        let h = self.sidewalk_width / 2.0;
        self.blocks.iter().any(|b| b.ring.inflate(h).contains(p) && !b.ring.inflate(-h).contains(p))
    }

    /// Traffic light state for a road lane's approach at time `t`.
    pub fn light_for(&self, lane: LaneId, t: f64) -> Option<LightState> {
        // Only signalised approaches have lights.
        let a = self.lanes[lane].approach?;
        (a.control == JunctionControl::Signal)
            .then(|| self.signals.state(a.arm.is_vertical(), self.junctions[a.node].signal_offset_s, t))
    }

    /// Where the light of an approach stands: across the junction, at the far right corner,
    /// so it can be seen from the stop line.
    pub fn light_position(&self, lane: LaneId) -> Option<Vec2> {
        let l = &self.lanes[lane];
        let a = l.approach?;
        let LaneKind::Road { road, heading, index } = l.kind else { return None };
        if a.control != JunctionControl::Signal {
            return None;
        }
        let n = self.roads[road].lanes_per_dir as f64;
        let right = heading.right().unit();
        let fwd = heading.unit();
        let area = self.junctions[a.node].area;
        let across = if heading.is_vertical() { area.height() } else { area.width() };
        let offset = (n - index as f64 - 0.5) * self.lane_width + 1.0;
        Some(l.path.end() + fwd * (across + 1.0) + right * offset)
    }
}

#[cfg(test)]
mod tests;
