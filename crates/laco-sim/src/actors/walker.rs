//! Pedestrians and cyclists: they walk (or ride) the sidewalk network, cross at
//! crosswalks on the walk signal, and a share of them break rules: they cross
//! on red and jaywalk mid-block. Scenario walkers stand still until their
//! trigger, then cross along a scripted line without looking.

use rand::RngExt;
use rapier2d::prelude::ColliderHandle;

use super::{ActorClass, ActorRef, ObjectState};
use crate::geom::{Pose2, Vec2};
use crate::map::{JunctionKind, Map, WalkEdgeKind};

#[derive(Clone, Debug, PartialEq)]
pub enum WalkMode {
    /// Along a walk-graph edge; `s` is the distance from the start node.
    Edge { edge: usize, forward: bool, s: f64 },
    /// At the kerb before a crosswalk.
    Waiting { edge: usize, forward: bool, ignore_light: bool },
    /// Straight across a road, off the crosswalks (jaywalking or scripted).
    Crossing { from: Vec2, to: Vec2, s: f64, resume: Option<(usize, bool, f64)> },
    /// Standing still (scenario walkers before their trigger and after crossing).
    Idle,
    /// Knocked down by a vehicle: out of the world.
    Down,
}

#[derive(Clone, Debug)]
pub struct Walker {
    pub id: u32,
    pub class: ActorClass,
    pub pos: Vec2,
    pub heading: f64,
    /// Current speed (0 while waiting or idle).
    pub speed: f64,
    pub desired_speed: f64,
    pub rule_breaker: bool,
    /// Lateral position on the sidewalk, positive towards the road.
    pub offset: f64,
    pub mode: WalkMode,
    pub next_jaywalk_t: f64,
    /// Ground truth for privileged drivers: where a scripted crossing will meet the road.
    pub threat: Option<[f64; 2]>,
    pub collider: ColliderHandle,
}

/// What a walker sees of the world.
pub struct WalkerView<'a> {
    pub map: &'a Map,
    pub time: f64,
    pub vehicles: &'a [ObjectState],
}

/// Mean time between jaywalking attempts of a rule-breaking walker.
const JAYWALK_MEAN_S: f64 = 45.0;

impl Walker {
    pub fn actor(&self) -> ActorRef {
        ActorRef::Walker(self.id)
    }

    pub fn is_down(&self) -> bool {
        self.mode == WalkMode::Down
    }

    /// Footprint: (length, width).
    pub fn size(&self) -> [f64; 2] {
        match self.class {
            ActorClass::Cyclist => [1.8, 0.7],
            _ => [0.6, 0.6],
        }
    }

    pub fn pose(&self) -> Pose2 {
        Pose2::new(self.pos.x, self.pos.y, self.heading)
    }

    /// The walker as the world knows it, on `map` (for its distance from the kerb).
    pub fn object(&self, map: &Map) -> ObjectState {
        let v = crate::geom::dir(self.heading) * self.speed;
        ObjectState {
            id: self.actor(),
            class: self.class,
            pose: self.pose(),
            velocity: [v.x, v.y],
            size: self.size(),
            lane: None,
            intent: None,
            hazard_lights: false,
            waiting_since: None,
            threat: self.threat,
            kerb_m: Some(super::kerb_distance(map, self.pos)),
        }
    }

    fn place_on_edge(&mut self, map: &Map, edge: usize, forward: bool, s: f64) {
        let e = &map.walk.edges[edge];
        let along = if forward { s } else { e.len - s };
        let base = map.walk.point(edge, along);
        let off = if matches!(e.kind, WalkEdgeKind::Sidewalk) { e.outward * self.offset } else { Vec2::zeros() };
        let target = base + off;
        let d = target - self.pos;
        if d.norm() > 1e-6 {
            self.heading = d.y.atan2(d.x);
        }
        self.pos = target;
    }

    /// Is it safe to step onto the road along a→b? No moving vehicle will be near the line soon.
    fn gap_ok(&self, view: &WalkerView, a: Vec2, b: Vec2, margin_s: f64) -> bool {
        let cross_t = (b - a).norm() / self.desired_speed.max(0.5) + margin_s;
        for o in view.vehicles {
            if o.class != ActorClass::Vehicle || o.speed() < 0.5 {
                continue;
            }
            if (o.pos() - a).norm() > 60.0 {
                continue;
            }
            let p0 = o.pos();
            let p1 = p0 + o.vel() * cross_t;
            if segment_distance(p0, p1, a, b) < 3.0 + 0.5 * o.size[0] {
                return false;
            }
        }
        true
    }

    /// One step of `dt` seconds.
    pub fn step(&mut self, view: &WalkerView, dt: f64, rng: &mut impl RngExt) {
        let map = view.map;
        match self.mode.clone() {
            WalkMode::Down | WalkMode::Idle => self.speed = 0.0,
            WalkMode::Waiting { edge, forward, ignore_light } => {
                self.speed = 0.0;
                let e = &map.walk.edges[edge];
                let WalkEdgeKind::Crosswalk(cw) = e.kind else {
                    self.mode = WalkMode::Edge { edge, forward, s: 0.0 };
                    return;
                };
                let cw = &map.crosswalks[cw];
                let node = &map.junctions[cw.node];
                let light_ok = node.kind != JunctionKind::Signal
                    || ignore_light
                    || map.signals.walk(cw.arm.is_vertical(), node.signal_offset_s, view.time);
                let (a, b) = if forward { (e.a, e.b) } else { (e.b, e.a) };
                let (pa, pb) = (map.walk.nodes[a], map.walk.nodes[b]);
                let margin = if self.rule_breaker { 0.5 } else { 1.5 };
                if light_ok && self.gap_ok(view, pa, pb, margin) {
                    self.mode = WalkMode::Edge { edge, forward, s: 0.0 };
                }
            }
            WalkMode::Edge { edge, forward, s } => {
                self.speed = self.desired_speed;
                let len = map.walk.edges[edge].len;
                let s1 = s + self.speed * dt;
                if s1 >= len {
                    let node = if forward { map.walk.edges[edge].b } else { map.walk.edges[edge].a };
                    self.arrive(map, edge, node, rng);
                    return;
                }
                self.place_on_edge(map, edge, forward, s1);
                self.mode = WalkMode::Edge { edge, forward, s: s1 };
                if self.rule_breaker
                    && view.time >= self.next_jaywalk_t
                    && matches!(map.walk.edges[edge].kind, WalkEdgeKind::Sidewalk)
                {
                    self.next_jaywalk_t = view.time + JAYWALK_MEAN_S * (0.5 + rng.random::<f64>());
                    if s1 > 15.0 && s1 < len - 15.0 {
                        self.try_jaywalk(view, edge);
                    }
                }
            }
            WalkMode::Crossing { from, to, s, resume } => {
                self.speed = self.desired_speed;
                let len = (to - from).norm();
                let s1 = s + self.speed * dt;
                let d = (to - from) / len.max(1e-9);
                self.heading = d.y.atan2(d.x);
                if s1 >= len {
                    self.pos = to;
                    self.mode = match resume {
                        Some((edge, forward, s)) => WalkMode::Edge { edge, forward, s },
                        None => WalkMode::Idle,
                    };
                    if resume.is_none() {
                        self.speed = 0.0;
                    }
                } else {
                    self.pos = from + d * s1;
                    self.mode = WalkMode::Crossing { from, to, s: s1, resume };
                }
            }
        }
    }

    /// At a node: pick the next edge (not straight back unless it is a dead end).
    fn arrive(&mut self, map: &Map, came: usize, node: usize, rng: &mut impl RngExt) {
        let options: Vec<usize> = map.walk.adjacent[node].iter().copied().filter(|&e| e != came).collect();
        let edge = if options.is_empty() { came } else { options[rng.random_range(0..options.len())] };
        let forward = map.walk.edges[edge].a == node;
        self.mode = match map.walk.edges[edge].kind {
            WalkEdgeKind::Crosswalk(_) => {
                // Wait a step back from the kerb, facing across (clear of cars turning the corner).
                let other = map.walk.other(edge, node);
                let d = (map.walk.nodes[other] - map.walk.nodes[node]).normalize();
                self.heading = d.y.atan2(d.x);
                self.pos = map.walk.nodes[node] - d * (0.5 * self.size()[0] + 0.6);
                WalkMode::Waiting { edge, forward, ignore_light: self.rule_breaker && rng.random_bool(0.5) }
            }
            WalkEdgeKind::Sidewalk => WalkMode::Edge { edge, forward, s: 0.0 },
        };
    }

    /// Crosses straight over the road to the facing sidewalk, if there is one and the gap is clear.
    fn try_jaywalk(&mut self, view: &WalkerView, edge: usize) {
        let map = view.map;
        let e = map.walk.edges[edge];
        let here = self.pos - e.outward * self.offset;
        let mut best: Option<(usize, f64, f64)> = None;
        for (k, f) in map.walk.edges.iter().enumerate() {
            if !matches!(f.kind, WalkEdgeKind::Sidewalk) || f.outward.dot(&e.outward) > -0.99 {
                continue;
            }
            let (fa, fb) = (map.walk.nodes[f.a], map.walk.nodes[f.b]);
            let dist = (fa - here).dot(&e.outward);
            if dist <= 1.0 || dist > 30.0 {
                continue;
            }
            let cross = here + e.outward * dist;
            let along = (cross - fa).dot(&((fb - fa) / f.len));
            if along < 5.0 || along > f.len - 5.0 {
                continue;
            }
            if best.is_none_or(|(_, d, _)| dist < d) {
                best = Some((k, dist, along));
            }
        }
        let Some((target_edge, dist, along)) = best else { return };
        let to = here + e.outward * dist;
        if !self.gap_ok(view, here, to, 1.0) {
            return;
        }
        let forward = (self.id as usize + target_edge) % 2 == 0;
        let s = if forward { along } else { map.walk.edges[target_edge].len - along };
        self.mode = WalkMode::Crossing { from: self.pos, to, s: 0.0, resume: Some((target_edge, forward, s)) };
    }
}

/// Shortest distance between segments p0→p1 and q0→q1.
pub fn segment_distance(p0: Vec2, p1: Vec2, q0: Vec2, q1: Vec2) -> f64 {
    if crate::geom::segment_intersection(p0, p1, q0, q1).is_some() {
        return 0.0;
    }
    let pt_seg = |p: Vec2, a: Vec2, b: Vec2| {
        let ab = b - a;
        let l2 = ab.norm_squared();
        if l2 < 1e-12 {
            return (p - a).norm();
        }
        let t = ((p - a).dot(&ab) / l2).clamp(0.0, 1.0);
        (p - (a + ab * t)).norm()
    };
    pt_seg(p0, q0, q1).min(pt_seg(p1, q0, q1)).min(pt_seg(q0, p0, p1)).min(pt_seg(q1, p0, p1))
}
