use super::*;
use crate::config::ConfigDoc;

fn town() -> Map {
    Map::default_map().expect("default map builds")
}

#[test]
fn default_map_has_the_grid_structure() {
    let m = town();
    assert_eq!(m.junctions.len(), 16);
    assert_eq!(m.roads.len(), 24);
    let arms: Vec<usize> = m.junctions.iter().map(|j| j.arm_count()).collect();
    assert_eq!(arms.iter().filter(|&&a| a == 4).count(), 4);
    assert_eq!(arms.iter().filter(|&&a| a == 3).count(), 8);
    assert_eq!(arms.iter().filter(|&&a| a == 2).count(), 4);
    assert!(m.junctions.iter().filter(|j| j.arm_count() == 2).all(|j| j.kind == JunctionKind::Bend));
    assert_eq!(m.junction_at([0, 1]).map(|j| j.kind), Some(JunctionKind::AllWayStop));
    assert_eq!(m.junction_at([1, 1]).map(|j| j.kind), Some(JunctionKind::Signal));
    // A two-way stop: the major road has no control, the minor road stops.
    let p = m.junction_at([2, 1]).unwrap();
    assert_eq!(p.kind, JunctionKind::Priority { major_vertical: false });
    assert_eq!(p.control_for(Dir::East), JunctionControl::None);
    assert_eq!(p.control_for(Dir::North), JunctionControl::Stop);
    let minor = m.approach_lane(p.id, Dir::North, 0).unwrap();
    assert_eq!(m.lanes[minor].approach.map(|a| a.control), Some(JunctionControl::Stop));
    assert_eq!(m.crosswalks.len(), 4 * 4 + 8);
    assert_eq!(m.blocks.len(), 9);
    assert!(m.buildings.len() >= 9 * 4, "blocks are split into lots");
    assert_eq!(m.props.len(), 4);
}

#[test]
fn lanes_drive_on_the_right() {
    let m = town();
    let j = m.junction_at([1, 1]).unwrap();
    // Coming in on the south arm means heading north, on the east side of the road.
    let l = m.approach_lane(j.id, Dir::South, 0).unwrap();
    let lane = &m.lanes[l];
    assert_eq!(lane.heading(), Some(Dir::North));
    assert!(lane.path.end().x > j.center.x);
    assert!((lane.path.end().y - j.area.min[1]).abs() < 1e-9, "lanes end at the junction box");
    assert_eq!(lane.approach.map(|a| a.arm), Some(Dir::South));
    // The outer lane is to the right of the inner one.
    let outer = m.approach_lane(j.id, Dir::South, 1).unwrap();
    assert_eq!(lane.right, Some(outer));
    assert!(m.lanes[outer].path.end().x > lane.path.end().x);
    assert_eq!(m.road_lane_at(lane.path.point_at(10.0)), Some(l));
}

#[test]
fn connectors_turn_from_the_right_lanes_and_conflict_sensibly() {
    let m = town();
    let j = m.junction_at([1, 1]).unwrap();
    let inner = m.approach_lane(j.id, Dir::South, 0).unwrap();
    let outer = m.approach_lane(j.id, Dir::South, 1).unwrap();
    let turns = |l: LaneId| -> Vec<Turn> { m.lanes[l].next.iter().filter_map(|&c| m.lanes[c].turn()).collect() };
    assert!(turns(inner).contains(&Turn::Left) && turns(inner).contains(&Turn::Straight));
    assert!(!turns(inner).contains(&Turn::Right));
    assert!(turns(outer).contains(&Turn::Right) && !turns(outer).contains(&Turn::Left));
    let left = m.lanes[inner].next.iter().copied().find(|&c| m.lanes[c].turn() == Some(Turn::Left)).unwrap();
    // The left turn from the south crosses straight traffic coming from the north.
    let north_in = m.approach_lane(j.id, Dir::North, 0).unwrap();
    let oncoming = m.lanes[north_in].next.iter().copied().find(|&c| m.lanes[c].turn() == Some(Turn::Straight)).unwrap();
    assert!(m.lanes[left].conflicts.contains(&oncoming));
    // A right turn does not conflict with the opposite right turn.
    let right = m.lanes[outer].next.iter().copied().find(|&c| m.lanes[c].turn() == Some(Turn::Right)).unwrap();
    let north_outer = m.approach_lane(j.id, Dir::North, 1).unwrap();
    let opp_right = m.lanes[north_outer].next.iter().copied().find(|&c| m.lanes[c].turn() == Some(Turn::Right)).unwrap();
    assert!(!m.lanes[right].conflicts.contains(&opp_right));
    // Turning right crosses the crosswalk of the east arm.
    assert!(m.lanes[right].crosswalks.iter().any(|&(cw, _)| m.crosswalks[cw].arm == Dir::East));
    // The connector's turn radius is reasonable.
    let k = m.lanes[right].path.curvature_at(m.lanes[right].path.len() / 2.0, 1.0).abs();
    assert!(k < 1.0 / 6.0, "right turn radius {:.1} m", 1.0 / k);
}

#[test]
fn signals_follow_the_plan() {
    let m = town();
    let j = m.junction_at([1, 1]).unwrap();
    let ns = m.approach_lane(j.id, Dir::South, 0).unwrap();
    let ew = m.approach_lane(j.id, Dir::West, 0).unwrap();
    for k in 0..200 {
        let t = k as f64 * 0.5;
        let a = m.light_for(ns, t).unwrap();
        let b = m.light_for(ew, t).unwrap();
        assert!(a == LightState::Red || b == LightState::Red);
    }
    let stop = m.junction_at([0, 1]).unwrap();
    let l = m.approach_lane(stop.id, Dir::South, 0).unwrap();
    assert_eq!(m.light_for(l, 0.0), None);
    assert_eq!(m.lanes[l].approach.map(|a| a.control), Some(JunctionControl::Stop));
    assert!(m.light_position(ns).is_some());
}

#[test]
fn sidewalks_and_crosswalks_form_a_connected_network() {
    let m = town();
    let g = &m.walk;
    let mut seen = vec![false; g.nodes.len()];
    let mut stack = vec![0];
    while let Some(n) = stack.pop() {
        if std::mem::replace(&mut seen[n], true) {
            continue;
        }
        for &e in &g.adjacent[n] {
            stack.push(g.other(e, n));
        }
    }
    assert!(seen.iter().all(|&s| s));
    for n in &g.nodes {
        assert!(m.on_sidewalk(*n));
    }
    for e in &g.edges {
        assert!(e.len > 1.0);
    }
}

#[test]
fn buildings_stay_off_roads_and_sidewalks() {
    let m = town();
    for b in &m.buildings {
        for r in &m.roads {
            assert!(!overlap(b, &r.area));
        }
        for j in &m.junctions {
            // The junction box is a rectangle whose corners reach over the sidewalks;
            // its carriageway is the cross of the two roads.
            let half = |vertical: bool| {
                m.roads
                    .iter()
                    .find(|r| r.vertical == vertical && r.nodes.contains(&j.id))
                    .map_or(0.0, |r| r.lanes_per_dir as f64 * m.lane_width)
            };
            let (hv, hh) = (half(true), half(false));
            let c = j.center;
            assert!(!overlap(b, &crate::geom::Rect::new(c.x - hv, j.area.min[1], c.x + hv, j.area.max[1])));
            assert!(!overlap(b, &crate::geom::Rect::new(j.area.min[0], c.y - hh, j.area.max[0], c.y + hh)));
        }
        assert!(!m.on_sidewalk(b.center()));
    }
}

fn overlap(a: &crate::geom::Rect, b: &crate::geom::Rect) -> bool {
    a.min[0] < b.max[0] && b.min[0] < a.max[0] && a.min[1] < b.max[1] && b.min[1] < a.max[1]
}

#[test]
fn bad_maps_are_rejected_with_file_line_and_field() {
    let text = DEFAULT_MAP_TOML.replace("xs = [-150.0, -50.0, 50.0, 150.0]", "xs = [-150.0, -140.0, 50.0, 150.0]");
    let err = Map::load(&ConfigDoc::from_text("bad.toml", text)).unwrap_err().to_string();
    assert!(err.starts_with("bad.toml:12:"), "{err}");
    assert!(err.contains("grid.xs[1]"), "{err}");

    let text = DEFAULT_MAP_TOML.replace("lanes_vertical = [2, 2, 2, 2]", "lanes_vertical = [2, 2, 9, 2]");
    let err = Map::load(&ConfigDoc::from_text("bad.toml", text)).unwrap_err().to_string();
    assert!(err.contains("grid.lanes_vertical[2]"), "{err}");

    let text = DEFAULT_MAP_TOML.replace("green_s = 12.0", "green_s = \"long\"");
    let err = Map::load(&ConfigDoc::from_text("bad.toml", text)).unwrap_err().to_string();
    assert!(err.contains("signals.green_s"), "{err}");

    let text = DEFAULT_MAP_TOML.replace("kind = \"kiosk\"", "kind = \"castle\"");
    let err = Map::load(&ConfigDoc::from_text("bad.toml", text)).unwrap_err().to_string();
    assert!(err.contains("prop[0].kind"), "{err}");
}
