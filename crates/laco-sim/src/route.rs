//! Routes: a start on a junction approach, a list of manoeuvres, an end point.
//! A [`Route`] is the dense reference path a connected vehicle follows and is
//! scored against, with the lanes, stop lines and junctions it passes.

use serde::{Deserialize, Serialize};

use crate::geom::{Path, Vec2};
use crate::map::{JunctionControl, Dir, LaneId, LaneKind, Map, NodeId, Turn};

/// Where a route starts: on the road entering `junction` from `arm`, `distance_m`
/// before the stop line, in lane `lane` (0 = next to the centre line).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteStart {
    pub junction: [usize; 2],
    pub arm: Dir,
    #[serde(default)]
    pub lane: usize,
    pub distance_m: f64,
}

/// A route as written in a suite file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteSpec {
    pub start: RouteStart,
    /// One manoeuvre per junction passed, in order.
    pub turns: Vec<Turn>,
    /// Distance past the last junction where the route ends.
    pub end_m: f64,
}

/// Why a [`RouteSpec`] does not fit the map: the field at fault and what is wrong.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RouteSpecError {
    pub field: String,
    pub message: String,
}

fn err(field: &str, message: impl Into<String>) -> RouteSpecError {
    RouteSpecError { field: field.to_string(), message: message.into() }
}

/// A stretch of the route on one lane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoutePiece {
    pub lane: LaneId,
    /// Route arc length where the piece starts and ends.
    pub s0: f64,
    pub s1: f64,
    /// Lane arc length at `s0` (route and lane advance at the same rate).
    pub lane_s0: f64,
}

/// A stop line the route crosses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RouteStop {
    pub s: f64,
    pub node: NodeId,
    /// The road lane ending at the stop line.
    pub lane: LaneId,
    pub control: JunctionControl,
}

/// A junction the route passes through.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RouteJunction {
    pub node: NodeId,
    pub connector: LaneId,
    pub s_in: f64,
    pub s_out: f64,
    pub turn: Turn,
}

#[derive(Clone, Debug)]
pub struct Route {
    pub path: Path,
    pub pieces: Vec<RoutePiece>,
    pub stops: Vec<RouteStop>,
    pub junctions: Vec<RouteJunction>,
}

/// Lane changes end this far before the stop line.
const CHANGE_END_BEFORE_STOP: f64 = 15.0;
/// Preferred length of a lane change.
const CHANGE_LEN: f64 = 25.0;

impl Route {
    /// Plans the spec on the map.
    pub fn plan(map: &Map, spec: &RouteSpec) -> Result<Route, RouteSpecError> {
        let st = &spec.start;
        let node = map
            .junction_at(st.junction)
            .ok_or_else(|| err("start.junction", format!("no junction at grid index {:?}", st.junction)))?
            .id;
        let mut lane = map.approach_lane(node, st.arm, st.lane).ok_or_else(|| {
            err("start", format!("junction {:?} has no lane {} coming in on its {:?} arm", st.junction, st.lane, st.arm))
        })?;
        let len = map.lanes[lane].path.len();
        if !(st.distance_m.is_finite() && st.distance_m > 0.0 && st.distance_m <= len) {
            return Err(err("start.distance_m", format!("must be in (0, {len:.1}] m, the length of that approach")));
        }
        if spec.turns.is_empty() {
            return Err(err("turns", "a route passes at least one junction"));
        }
        let mut lane_s = len - st.distance_m;
        let mut b = Builder { pts: Vec::new(), pieces: Vec::new(), stops: Vec::new(), junctions: Vec::new(), s: 0.0 };
        for (k, &turn) in spec.turns.iter().enumerate() {
            let field = format!("turns[{k}]");
            let has = |l: LaneId| map.lanes[l].next.iter().copied().find(|&c| map.lanes[c].turn() == Some(turn));
            let (target, connector) = match has(lane) {
                Some(c) => (lane, c),
                None => siblings(map, lane)
                    .into_iter()
                    .find_map(|l| has(l).map(|c| (l, c)))
                    .ok_or_else(|| err(&field, format!("cannot turn {turn:?} at this junction")))?,
            };
            let llen = map.lanes[lane].path.len();
            if target != lane {
                let end = llen - CHANGE_END_BEFORE_STOP;
                let start = (end - CHANGE_LEN).max(lane_s + 2.0);
                let end = end.max(start + 10.0).min(llen - 2.0);
                if end - start < 8.0 {
                    return Err(err(&field, "no room to change lanes before this junction; start further back"));
                }
                b.road(map, lane, lane_s, start);
                b.change(map, lane, target, start, end);
                lane = target;
                lane_s = end;
            }
            b.road(map, lane, lane_s, llen);
            let approach = map.lanes[lane].approach.ok_or_else(|| err(&field, "lane does not end at a junction"))?;
            if approach.control != JunctionControl::None {
                b.stops.push(RouteStop { s: b.s, node: approach.node, lane, control: approach.control });
            }
            let s_in = b.s;
            b.lane_whole(map, connector);
            b.junctions.push(RouteJunction { node: approach.node, connector, s_in, s_out: b.s, turn });
            let LaneKind::Junction { to, .. } = map.lanes[connector].kind else {
                return Err(err(&field, "internal: connector without exit lane"));
            };
            lane = to;
            lane_s = 0.0;
        }
        let llen = map.lanes[lane].path.len();
        if !(spec.end_m.is_finite() && spec.end_m >= 1.0 && spec.end_m <= llen - 1.0) {
            return Err(err("end_m", format!("must be in [1, {:.1}] m, the length of the last road", llen - 1.0)));
        }
        b.road(map, lane, 0.0, spec.end_m);
        Ok(Route { path: Path::new(b.pts), pieces: b.pieces, stops: b.stops, junctions: b.junctions })
    }

    pub fn len(&self) -> f64 {
        self.path.len()
    }
    pub fn is_empty(&self) -> bool {
        self.path.is_empty()
    }
    pub fn target(&self) -> Vec2 {
        self.path.end()
    }

    /// The piece covering route arc length `s`.
    pub fn piece_at(&self, s: f64) -> &RoutePiece {
        let i = self.pieces.partition_point(|p| p.s1 <= s).min(self.pieces.len().saturating_sub(1));
        &self.pieces[i]
    }

    /// The lane of the route at `s`.
    pub fn lane_at(&self, s: f64) -> LaneId {
        self.piece_at(s).lane
    }

    /// The next stop line at or after `s`.
    pub fn next_stop(&self, s: f64) -> Option<&RouteStop> {
        self.stops.iter().find(|st| st.s >= s)
    }

    /// The junction the route is in, or enters next, at or after `s`.
    pub fn next_junction(&self, s: f64) -> Option<&RouteJunction> {
        self.junctions.iter().find(|j| j.s_out >= s)
    }
}

/// Road lanes of the same road and direction as `lane`, nearest first.
fn siblings(map: &Map, lane: LaneId) -> Vec<LaneId> {
    let mut out = Vec::new();
    let (mut l, mut r) = (map.lanes[lane].left, map.lanes[lane].right);
    while l.is_some() || r.is_some() {
        if let Some(x) = r {
            out.push(x);
            r = map.lanes[x].right;
        }
        if let Some(x) = l {
            out.push(x);
            l = map.lanes[x].left;
        }
    }
    out
}

struct Builder {
    pts: Vec<Vec2>,
    pieces: Vec<RoutePiece>,
    stops: Vec<RouteStop>,
    junctions: Vec<RouteJunction>,
    /// Route arc length reached so far.
    s: f64,
}

impl Builder {
    fn push_piece(&mut self, lane: LaneId, lane_s0: f64, len: f64) {
        if len <= 0.0 {
            return;
        }
        self.pieces.push(RoutePiece { lane, s0: self.s, s1: self.s + len, lane_s0 });
        self.s += len;
    }

    /// Follows a road lane from `a` to `b` (lane arc lengths).
    fn road(&mut self, map: &Map, lane: LaneId, a: f64, b: f64) {
        let path = &map.lanes[lane].path;
        let n = ((b - a) / 1.0).ceil().max(1.0) as usize;
        for i in 0..=n {
            self.pts.push(path.point_at(a + (b - a) * i as f64 / n as f64));
        }
        self.push_piece(lane, a, b - a);
    }

    /// A smooth lane change between two parallel road lanes of one road, between `a` and `b`.
    fn change(&mut self, map: &Map, from: LaneId, to: LaneId, a: f64, b: f64) {
        let (pa, pb) = (&map.lanes[from].path, &map.lanes[to].path);
        let n = ((b - a) / 1.0).ceil().max(2.0) as usize;
        for i in 0..=n {
            let u = i as f64 / n as f64;
            let w = u * u * (3.0 - 2.0 * u);
            let s = a + (b - a) * u;
            self.pts.push(pa.point_at(s) * (1.0 - w) + pb.point_at(s) * w);
        }
        // The lateral offset makes the path a little longer than the lanes: split the
        // actual arc length evenly between the two lanes.
        let pts = &self.pts[self.pts.len() - n - 1..];
        let arc: f64 = pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
        let mid = 0.5 * (a + b);
        self.push_piece(from, a, 0.5 * arc);
        self.push_piece(to, mid, 0.5 * arc);
    }

    fn lane_whole(&mut self, map: &Map, lane: LaneId) {
        let path = &map.lanes[lane].path;
        self.pts.extend_from_slice(path.points());
        self.push_piece(lane, 0.0, path.len());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(arm: Dir, lane: usize, turns: &[Turn]) -> RouteSpec {
        RouteSpec {
            start: RouteStart { junction: [1, 1], arm, lane, distance_m: 50.0 },
            turns: turns.to_vec(),
            end_m: 50.0,
        }
    }

    #[test]
    fn a_left_turn_route_has_the_expected_shape() {
        let map = Map::default_map().unwrap();
        let r = Route::plan(&map, &spec(Dir::South, 0, &[Turn::Left])).unwrap();
        let j = map.junction_at([1, 1]).unwrap();
        // Starts heading north, ends heading west.
        assert!((r.path.heading_at(1.0) - Dir::North.yaw()).abs() < 1e-6);
        assert!((r.path.heading_at(r.len() - 1.0) - Dir::West.yaw()).abs() < 1e-6);
        assert!(r.target().x < j.center.x - 40.0);
        assert_eq!(r.stops.len(), 1);
        assert_eq!(r.junctions.len(), 1);
        assert!((r.stops[0].s - 50.0).abs() < 1e-6);
        assert!(r.len() > 110.0 && r.len() < 140.0, "{}", r.len());
        // Piece lengths add up to the path.
        let total: f64 = r.pieces.iter().map(|p| p.s1 - p.s0).sum();
        assert!((total - r.len()).abs() < 0.5, "{total} vs {}", r.len());
    }

    #[test]
    fn a_turn_from_the_wrong_lane_inserts_a_lane_change() {
        let map = Map::default_map().unwrap();
        let r = Route::plan(&map, &spec(Dir::South, 1, &[Turn::Left])).unwrap();
        let lanes: Vec<LaneId> = r.pieces.iter().map(|p| p.lane).collect();
        let inner = map.approach_lane(map.junction_at([1, 1]).unwrap().id, Dir::South, 0).unwrap();
        let outer = map.approach_lane(map.junction_at([1, 1]).unwrap().id, Dir::South, 1).unwrap();
        assert_eq!(lanes[0], outer);
        assert!(lanes.contains(&inner));
        assert_eq!(r.stops[0].lane, inner);
    }

    #[test]
    fn bad_specs_name_the_field() {
        let map = Map::default_map().unwrap();
        let mut s = spec(Dir::South, 0, &[Turn::Left]);
        s.start.distance_m = 500.0;
        assert_eq!(Route::plan(&map, &s).unwrap_err().field, "start.distance_m");
        let mut s = spec(Dir::South, 0, &[Turn::Left]);
        s.end_m = 400.0;
        assert_eq!(Route::plan(&map, &s).unwrap_err().field, "end_m");
        let mut s = spec(Dir::South, 0, &[Turn::Left]);
        s.start.junction = [9, 9];
        assert_eq!(Route::plan(&map, &s).unwrap_err().field, "start.junction");
        // Corner junction [0, 0] has only north and east arms: from the north, only left (to the east).
        let s = RouteSpec {
            start: RouteStart { junction: [0, 0], arm: Dir::North, lane: 0, distance_m: 30.0 },
            turns: vec![Turn::Right],
            end_m: 30.0,
        };
        assert_eq!(Route::plan(&map, &s).unwrap_err().field, "turns[0]");
    }

    #[test]
    fn multi_junction_routes_chain() {
        let map = Map::default_map().unwrap();
        let s = RouteSpec {
            start: RouteStart { junction: [1, 1], arm: Dir::South, lane: 1, distance_m: 40.0 },
            turns: vec![Turn::Straight, Turn::Right],
            end_m: 30.0,
        };
        let r = Route::plan(&map, &s).unwrap();
        assert_eq!(r.junctions.len(), 2);
        assert_eq!(r.junctions[1].node, map.junction_at([1, 2]).unwrap().id);
        assert!((r.path.heading_at(r.len() - 1.0) - Dir::East.yaw()).abs() < 1e-6);
    }
}
