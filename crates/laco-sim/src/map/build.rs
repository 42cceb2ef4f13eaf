//! From a [`MapConfig`] to a [`Map`]: validation, junctions, roads, lanes,
//! connectors and their conflicts, crosswalks, sidewalks, buildings, props.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::config::{ControlKind, MapConfig};
use super::signals::SignalPlan;
use super::walk::{WalkEdgeKind, WalkGraph};
use super::*;
use crate::config::{ConfigDoc, ConfigError};
use crate::geom::{Path, Rect, Vec2, segment_intersection, v2};

/// The grid's dimensions: lane and sidewalk widths and each street's lanes per direction.
struct Grid {
    w: f64,
    sw: f64,
    nx: usize,
    ny: usize,
    lanes_v: Vec<usize>,
    lanes_h: Vec<usize>,
}

impl Grid {
    fn new(cfg: &MapConfig) -> Grid {
        let (nx, ny) = (cfg.grid.xs.len(), cfg.grid.ys.len());
        Grid {
            w: cfg.lane_width_m,
            sw: cfg.sidewalk_width_m,
            nx,
            ny,
            lanes_v: lanes_or_default(&cfg.grid.lanes_vertical, nx),
            lanes_h: lanes_or_default(&cfg.grid.lanes_horizontal, ny),
        }
    }
    /// Half the width of vertical street `i` and of horizontal street `j`.
    fn half_v(&self, i: usize) -> f64 {
        self.lanes_v[i] as f64 * self.w
    }
    fn half_h(&self, j: usize) -> f64 {
        self.lanes_h[j] as f64 * self.w
    }
    fn node_id(&self, i: usize, j: usize) -> NodeId {
        j * self.nx + i
    }
    /// The block between streets `ci`, `ci + 1` and `cj`, `cj + 1`.
    fn cell(&self, ci: usize, cj: usize) -> usize {
        cj * (self.nx - 1) + ci
    }
}

/// Builds the town; `doc` locates errors in the file the config came from. Stages:
/// junctions, roads and their lanes, junction control, connectors, blocks and sidewalks,
/// crosswalks, buildings, props.
pub fn build_map(cfg: &MapConfig, doc: &ConfigDoc) -> Result<Map, ConfigError> {
    validate(cfg, doc)?;
    let grid = Grid::new(cfg);
    let signals = SignalPlan {
        green_s: cfg.signals.green_s,
        yellow_s: cfg.signals.yellow_s,
        all_red_s: cfg.signals.all_red_s,
    };
    let mut junctions = junctions_of(cfg, &grid, &signals);
    let (roads, mut lanes) = roads_of(&grid, &mut junctions);
    assign_control(cfg, &mut junctions, &mut lanes);
    let (nx, ny) = (grid.nx, grid.ny);
    let mut map = Map {
        name: cfg.name.clone(),
        lane_width: grid.w,
        sidewalk_width: grid.sw,
        speed_limit: cfg.speed_limit_mps,
        xs: cfg.grid.xs.clone(),
        ys: cfg.grid.ys.clone(),
        junctions,
        roads,
        lanes,
        blocks: Vec::new(),
        crosswalks: Vec::new(),
        buildings: Vec::new(),
        props: Vec::new(),
        signals,
        walk: WalkGraph::default(),
        bounds: Rect::new(
            cfg.grid.xs[0] - 30.0,
            cfg.grid.ys[0] - 30.0,
            cfg.grid.xs[nx - 1] + 30.0,
            cfg.grid.ys[ny - 1] + 30.0,
        ),
    };
    for node in 0..map.junctions.len() {
        add_connectors(&mut map, node);
    }
    let corner_nodes = add_blocks(&mut map, cfg, &grid);
    add_crosswalks(&mut map, &grid, &corner_nodes);
    mark_lane_crosswalks(&mut map);
    add_buildings(&mut map, cfg);
    add_props(&mut map, cfg, doc)?;
    Ok(map)
}

/// One junction per grid node, its area the crossing streets plus the corner radius.
fn junctions_of(cfg: &MapConfig, grid: &Grid, signals: &SignalPlan) -> Vec<Junction> {
    let r = cfg.corner_radius_m;
    let mut junctions = Vec::with_capacity(grid.nx * grid.ny);
    for j in 0..grid.ny {
        for i in 0..grid.nx {
            let c = v2(cfg.grid.xs[i], cfg.grid.ys[j]);
            let (hx, hy) = (grid.half_v(i) + r, grid.half_h(j) + r);
            junctions.push(Junction {
                id: grid.node_id(i, j),
                grid: [i, j],
                center: c,
                area: Rect::new(c.x - hx, c.y - hy, c.x + hx, c.y + hy),
                arms: [None; 4],
                kind: JunctionKind::Bend,
                signal_offset_s: ((i + j) as f64 * cfg.signals.offset_step_s).rem_euclid(signals.cycle_s()),
            });
        }
    }
    junctions
}

/// Every street segment between neighbouring junctions, with its lanes both ways.
fn roads_of(grid: &Grid, junctions: &mut [Junction]) -> (Vec<Road>, Vec<Lane>) {
    let mut roads: Vec<Road> = Vec::new();
    let mut lanes: Vec<Lane> = Vec::new();
    for (i, &n) in grid.lanes_v.iter().enumerate() {
        for j in 0..grid.ny - 1 {
            add_road(&mut roads, &mut lanes, junctions, true, [grid.node_id(i, j), grid.node_id(i, j + 1)], n, grid.w);
        }
    }
    for (j, &n) in grid.lanes_h.iter().enumerate() {
        for i in 0..grid.nx - 1 {
            add_road(&mut roads, &mut lanes, junctions, false, [grid.node_id(i, j), grid.node_id(i + 1, j)], n, grid.w);
        }
    }
    (roads, lanes)
}

/// A road from junction `a` to `b` (north- or eastwards) with `n` lanes of width `w` each way.
fn add_road(roads: &mut Vec<Road>, lanes: &mut Vec<Lane>, junctions: &mut [Junction], vertical: bool, [a, b]: [NodeId; 2], n: usize, w: f64) {
    let id = roads.len();
    let (ja, jb) = (&junctions[a], &junctions[b]);
    let (p0, p1) = if vertical {
        (v2(ja.center.x, ja.area.max[1]), v2(jb.center.x, jb.area.min[1]))
    } else {
        (v2(ja.area.max[0], ja.center.y), v2(jb.area.min[0], jb.center.y))
    };
    let half = n as f64 * w;
    let area = if vertical {
        Rect::new(p0.x - half, p0.y, p0.x + half, p1.y)
    } else {
        Rect::new(p0.x, p0.y - half, p1.x, p0.y + half)
    };
    let up = if vertical { Dir::North } else { Dir::East };
    let mut lanes_up = Vec::new();
    let mut lanes_down = Vec::new();
    for (heading, list) in [(up, &mut lanes_up), (up.opposite(), &mut lanes_down)] {
        let right = heading.right().unit();
        let (from, to) = if heading == up { (p0, p1) } else { (p1, p0) };
        let end_node = if heading == up { b } else { a };
        for k in 0..n {
            let off = right * ((k as f64 + 0.5) * w);
            let (s, e) = (from + off, to + off);
            let lid = lanes.len();
            let hw = right * (w / 2.0);
            let area = Rect::new((s - hw).x, (s - hw).y, (e + hw).x, (e + hw).y);
            lanes.push(Lane {
                id: lid,
                kind: LaneKind::Road { road: id, heading, index: k },
                path: Path::new([s, e]),
                next: Vec::new(),
                prev: Vec::new(),
                left: None,
                right: None,
                approach: Some(Approach { node: end_node, arm: heading.opposite(), control: JunctionControl::None }),
                conflicts: Vec::new(),
                crosswalks: Vec::new(),
                area,
            });
            list.push(lid);
        }
        for k in 0..n {
            lanes[list[k]].left = (k > 0).then(|| list[k - 1]);
            lanes[list[k]].right = list.get(k + 1).copied();
        }
    }
    junctions[a].arms[up.index()] = Some(id);
    junctions[b].arms[up.opposite().index()] = Some(id);
    roads.push(Road { id, vertical, nodes: [a, b], lanes_per_dir: n, center: [p0, p1], lanes_up, lanes_down, area });
}

/// Each junction's control (bend, priority, all-way stop, signal) and each approach's.
fn assign_control(cfg: &MapConfig, junctions: &mut [Junction], lanes: &mut [Lane]) {
    for jn in junctions.iter_mut() {
        let priority = cfg.junctions.priority.iter().find(|p| p.at == jn.grid);
        jn.kind = if jn.arm_count() <= 2 {
            JunctionKind::Bend
        } else if let Some(p) = priority {
            JunctionKind::Priority { major_vertical: p.major == super::config::Axis::Vertical }
        } else if cfg.junctions.stop.contains(&jn.grid) {
            JunctionKind::AllWayStop
        } else if cfg.junctions.signal.contains(&jn.grid) {
            JunctionKind::Signal
        } else {
            match cfg.junctions.default {
                ControlKind::Signal => JunctionKind::Signal,
                ControlKind::Stop => JunctionKind::AllWayStop,
            }
        };
    }
    for lane in lanes.iter_mut() {
        if let Some(a) = &mut lane.approach {
            a.control = junctions[a.node].control_for(a.arm);
        }
    }
}

/// The blocks between the streets and the sidewalk ring around each (walk graph nodes and
/// edges). Returns each block's ring corners: index 0 = SW, 1 = SE, 2 = NE, 3 = NW.
fn add_blocks(map: &mut Map, cfg: &MapConfig, grid: &Grid) -> Vec<[usize; 4]> {
    for cj in 0..grid.ny - 1 {
        for ci in 0..grid.nx - 1 {
            let area = Rect::new(
                cfg.grid.xs[ci] + grid.half_v(ci),
                cfg.grid.ys[cj] + grid.half_h(cj),
                cfg.grid.xs[ci + 1] - grid.half_v(ci + 1),
                cfg.grid.ys[cj + 1] - grid.half_h(cj + 1),
            );
            map.blocks.push(Block { area, ring: area.inflate(-grid.sw / 2.0) });
        }
    }
    let mut corner_nodes = Vec::with_capacity(map.blocks.len());
    for b in &map.blocks {
        let r = b.ring;
        let ids = [
            map.walk.add_node(v2(r.min[0], r.min[1])),
            map.walk.add_node(v2(r.max[0], r.min[1])),
            map.walk.add_node(v2(r.max[0], r.max[1])),
            map.walk.add_node(v2(r.min[0], r.max[1])),
        ];
        for k in 0..4 {
            map.walk.add_edge(ids[k], ids[(k + 1) % 4], WalkEdgeKind::Sidewalk);
        }
        corner_nodes.push(ids);
    }
    corner_nodes
}

/// A crosswalk over every arm of every junction that has blocks on both sides, joining
/// their sidewalk corners in the walk graph.
fn add_crosswalks(map: &mut Map, grid: &Grid, corner_nodes: &[[usize; 4]]) {
    let (nx, ny, sw) = (grid.nx, grid.ny, grid.sw);
    for jn in 0..map.junctions.len() {
        let [i, j] = map.junctions[jn].grid;
        let c = map.junctions[jn].center;
        let (hv, hh) = (grid.half_v(i), grid.half_h(j));
        // (arm, first block cell and its corner, second block cell and its corner, area)
        type Side = Option<(usize, usize)>;
        let mut arms: Vec<(Dir, Side, Side, Rect)> = Vec::new();
        let ok = |ci: isize, cj: isize| (ci >= 0 && cj >= 0 && (ci as usize) < nx - 1 && (cj as usize) < ny - 1).then(|| grid.cell(ci as usize, cj as usize));
        let (ii, jj) = (i as isize, j as isize);
        arms.push((Dir::North, ok(ii - 1, jj).map(|b| (b, 1)), ok(ii, jj).map(|b| (b, 0)), Rect::new(c.x - hv, c.y + hh, c.x + hv, c.y + hh + sw)));
        arms.push((Dir::South, ok(ii - 1, jj - 1).map(|b| (b, 2)), ok(ii, jj - 1).map(|b| (b, 3)), Rect::new(c.x - hv, c.y - hh - sw, c.x + hv, c.y - hh)));
        arms.push((Dir::East, ok(ii, jj).map(|b| (b, 0)), ok(ii, jj - 1).map(|b| (b, 3)), Rect::new(c.x + hv, c.y - hh, c.x + hv + sw, c.y + hh)));
        arms.push((Dir::West, ok(ii - 1, jj).map(|b| (b, 1)), ok(ii - 1, jj - 1).map(|b| (b, 2)), Rect::new(c.x - hv - sw, c.y - hh, c.x - hv, c.y + hh)));
        for (arm, a, b, area) in arms {
            let (Some((ba, ca)), Some((bb, cb))) = (a, b) else { continue };
            if map.junctions[jn].arms[arm.index()].is_none() {
                continue;
            }
            let id = map.crosswalks.len();
            let ends = [corner_nodes[ba][ca], corner_nodes[bb][cb]];
            map.walk.add_edge(ends[0], ends[1], WalkEdgeKind::Crosswalk(id));
            map.crosswalks.push(Crosswalk { id, node: jn, arm, area, ends });
        }
    }
}

/// Where each connector first enters each crosswalk of its junction.
fn mark_lane_crosswalks(map: &mut Map) {
    for lid in 0..map.lanes.len() {
        let Some(node) = map.lanes[lid].node() else { continue };
        let mut hits = Vec::new();
        for cw in map.crosswalks.iter().filter(|c| c.node == node) {
            if let Some(s) = first_entry(&map.lanes[lid].path, &cw.area) {
                hits.push((cw.id, s));
            }
        }
        map.lanes[lid].crosswalks = hits;
    }
}

/// Buildings on lots split from each block behind the sidewalk and setback (seeded).
fn add_buildings(map: &mut Map, cfg: &MapConfig) {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.buildings.seed);
    for b in 0..map.blocks.len() {
        let area = map.blocks[b].area.inflate(-(cfg.sidewalk_width_m + cfg.buildings.setback_m));
        let xs = split_lots(area.min[0], area.max[0], &cfg.buildings, &mut rng);
        let ys = split_lots(area.min[1], area.max[1], &cfg.buildings, &mut rng);
        for &(x0, x1) in &xs {
            for &(y0, y1) in &ys {
                map.buildings.push(Rect::new(x0, y0, x1, y1));
            }
        }
    }
}

/// The configured props, checked (positive size, inside the map).
fn add_props(map: &mut Map, cfg: &MapConfig, doc: &ConfigDoc) -> Result<(), ConfigError> {
    for (k, p) in cfg.props.iter().enumerate() {
        let size = p.size.unwrap_or(p.kind.default_size());
        if size[0] <= 0.0 || size[1] <= 0.0 {
            return Err(doc.error(format!("prop[{k}].size"), "sizes must be positive"));
        }
        let center = v2(p.position[0], p.position[1]);
        if !map.bounds.contains(center) {
            return Err(doc.error(format!("prop[{k}].position"), "outside the map"));
        }
        map.props.push(Prop { kind: p.kind, center, heading: p.heading_deg.to_radians(), size });
    }
    Ok(())
}

fn lanes_or_default(v: &[usize], n: usize) -> Vec<usize> {
    if v.is_empty() { vec![2; n] } else { v.to_vec() }
}

fn validate(cfg: &MapConfig, doc: &ConfigDoc) -> Result<(), ConfigError> {
    let positive = [
        ("lane_width_m", cfg.lane_width_m),
        ("sidewalk_width_m", cfg.sidewalk_width_m),
        ("corner_radius_m", cfg.corner_radius_m),
        ("speed_limit_mps", cfg.speed_limit_mps),
        ("signals.green_s", cfg.signals.green_s),
        ("signals.yellow_s", cfg.signals.yellow_s),
        ("buildings.min_lot_m", cfg.buildings.min_lot_m),
        ("buildings.alley_m", cfg.buildings.alley_m),
    ];
    for (field, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(doc.error(field, format!("must be a positive number, got {v}")));
        }
    }
    if !(cfg.signals.all_red_s.is_finite() && cfg.signals.all_red_s >= 0.0) {
        return Err(doc.error("signals.all_red_s", "must be zero or positive"));
    }
    if cfg.corner_radius_m < cfg.sidewalk_width_m + 1.0 {
        return Err(doc.error("corner_radius_m", "must exceed sidewalk_width_m by at least 1 m (the crosswalk lies inside it)"));
    }
    if cfg.buildings.max_lot_m < cfg.buildings.min_lot_m {
        return Err(doc.error("buildings.max_lot_m", "must not be smaller than min_lot_m"));
    }
    for (name, v, lanes) in [
        ("grid.xs", &cfg.grid.xs, &cfg.grid.lanes_vertical),
        ("grid.ys", &cfg.grid.ys, &cfg.grid.lanes_horizontal),
    ] {
        if v.len() < 2 {
            return Err(doc.error(name, "needs at least two roads"));
        }
        let lane_field = if name == "grid.xs" { "grid.lanes_vertical" } else { "grid.lanes_horizontal" };
        if !lanes.is_empty() && lanes.len() != v.len() {
            return Err(doc.error(lane_field, format!("needs one entry per road ({}), got {}", v.len(), lanes.len())));
        }
        for (k, &n) in lanes.iter().enumerate() {
            if !(1..=4).contains(&n) {
                return Err(doc.error(format!("{lane_field}[{k}]"), "lanes per direction must be 1 to 4"));
            }
        }
        let half = |k: usize| lanes.get(k).copied().unwrap_or(2) as f64 * cfg.lane_width_m + cfg.corner_radius_m;
        for k in 1..v.len() {
            if !v[k].is_finite() {
                return Err(doc.error(format!("{name}[{k}]"), "must be a finite number"));
            }
            let gap = v[k] - v[k - 1];
            let need = half(k) + half(k - 1) + 20.0;
            if gap < need {
                return Err(doc.error(
                    format!("{name}[{k}]"),
                    format!("roads must increase and be at least {need:.1} m apart (junction boxes plus 20 m of road), got {gap:.1} m"),
                ));
            }
        }
    }
    let priority: Vec<[usize; 2]> = cfg.junctions.priority.iter().map(|p| p.at).collect();
    for (field, list) in [
        ("junctions.stop", &cfg.junctions.stop),
        ("junctions.signal", &cfg.junctions.signal),
        ("junctions.priority", &priority),
    ] {
        for (k, g) in list.iter().enumerate() {
            let at = if field == "junctions.priority" { format!("{field}[{k}].at") } else { format!("{field}[{k}]") };
            if g[0] >= cfg.grid.xs.len() || g[1] >= cfg.grid.ys.len() {
                return Err(doc.error(at, format!("junction [{}, {}] is not on the grid", g[0], g[1])));
            }
        }
    }
    Ok(())
}

/// Splits [lo, hi] into lots separated by alleys.
fn split_lots(lo: f64, hi: f64, cfg: &super::config::BuildingConfig, rng: &mut ChaCha8Rng) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut x = lo;
    while hi - x > cfg.min_lot_m {
        let mut len = cfg.min_lot_m + rng.random::<f64>() * (cfg.max_lot_m - cfg.min_lot_m);
        // Avoid a sliver at the end: take the rest if what would remain is too small.
        if hi - (x + len) < cfg.min_lot_m + cfg.alley_m {
            len = hi - x;
        }
        out.push((x, x + len));
        x += len + cfg.alley_m;
    }
    if out.is_empty() && hi - lo > 2.0 {
        out.push((lo, hi));
    }
    out
}

/// Arc length where `path` first enters `area`.
fn first_entry(path: &Path, area: &Rect) -> Option<f64> {
    let n = (path.len() / 0.25).ceil() as usize;
    (0..=n).map(|k| k as f64 * 0.25).find(|&s| area.contains(path.point_at(s)))
}

/// Lane connectors of one junction, and which of them conflict.
fn add_connectors(map: &mut Map, node: NodeId) {
    let mut created = Vec::new();
    for arm in Dir::ALL {
        if map.junctions[node].arms[arm.index()].is_none() {
            continue;
        }
        let heading = arm.opposite();
        let n_in = map.roads[map.junctions[node].arms[arm.index()].unwrap_or_default()].lanes_per_dir;
        for turn in [Turn::Left, Turn::Straight, Turn::Right] {
            let out = turn.apply(heading);
            let Some(out_road) = map.junctions[node].arms[out.index()] else { continue };
            let n_out = map.roads[out_road].lanes_per_dir;
            let pairs: Vec<(usize, usize)> = match turn {
                Turn::Straight => (0..n_in.min(n_out)).map(|k| (k, k)).collect(),
                Turn::Left => vec![(0, 0)],
                Turn::Right => vec![(n_in - 1, n_out - 1)],
            };
            for (ki, ko) in pairs {
                let (Some(from), Some(to)) = (map.approach_lane(node, arm, ki), map.exit_lane(node, out, ko)) else {
                    continue;
                };
                let p0 = map.lanes[from].path.end();
                let p1 = map.lanes[to].path.start();
                let path = connector_path(p0, heading.unit(), p1, out.unit());
                let pts = path.points();
                let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
                for p in pts {
                    x0 = x0.min(p.x);
                    y0 = y0.min(p.y);
                    x1 = x1.max(p.x);
                    y1 = y1.max(p.y);
                }
                let id = map.lanes.len();
                map.lanes.push(Lane {
                    id,
                    kind: LaneKind::Junction { node, from, to, turn },
                    path,
                    next: vec![to],
                    prev: vec![from],
                    left: None,
                    right: None,
                    approach: None,
                    conflicts: Vec::new(),
                    crosswalks: Vec::new(),
                    area: Rect::new(x0, y0, x1, y1).inflate(map.lane_width / 2.0),
                });
                map.lanes[from].next.push(id);
                map.lanes[to].prev.push(id);
                created.push(id);
            }
        }
    }
    for &a in &created {
        for &b in &created {
            if a == b {
                continue;
            }
            let (LaneKind::Junction { from: fa, to: ta, .. }, LaneKind::Junction { from: fb, to: tb, .. }) =
                (&map.lanes[a].kind, &map.lanes[b].kind)
            else {
                continue;
            };
            if fa == fb {
                continue;
            }
            if ta == tb || paths_cross(&map.lanes[a].path, &map.lanes[b].path) {
                map.lanes[a].conflicts.push(b);
            }
        }
    }
}

/// Whether two connector paths cross (ignoring touching end points).
fn paths_cross(a: &Path, b: &Path) -> bool {
    let (pa, pb) = (a.points(), b.points());
    for i in 1..pa.len() {
        for j in 1..pb.len() {
            if let Some((t, u)) = segment_intersection(pa[i - 1], pa[i], pb[j - 1], pb[j]) {
                let end_a = (i == 1 && t < 1e-6) || (i == pa.len() - 1 && t > 1.0 - 1e-6);
                let end_b = (j == 1 && u < 1e-6) || (j == pb.len() - 1 && u > 1.0 - 1e-6);
                if !(end_a && end_b) {
                    return true;
                }
            }
        }
    }
    false
}

/// A smooth connector: straight line, or a cubic Bézier close to a circular arc.
fn connector_path(p0: Vec2, d0: Vec2, p1: Vec2, d1: Vec2) -> Path {
    if d0.dot(&d1) > 0.99 {
        return Path::new([p0, p1]);
    }
    // Corner where the two lane lines meet.
    let t = crate::geom::cross(p1 - p0, d1) / crate::geom::cross(d0, d1);
    let corner = p0 + d0 * t;
    let a = (corner - p0).norm();
    let b = (p1 - corner).norm();
    const K: f64 = 0.5523;
    let c0 = p0 + d0 * (K * a);
    let c1 = p1 - d1 * (K * b);
    let n = (((a + b) / 0.5).ceil() as usize).max(8);
    Path::new((0..=n).map(|i| {
        let u = i as f64 / n as f64;
        let v = 1.0 - u;
        p0 * (v * v * v) + c0 * (3.0 * v * v * u) + c1 * (3.0 * v * u * u) + p1 * (u * u * u)
    }))
}
