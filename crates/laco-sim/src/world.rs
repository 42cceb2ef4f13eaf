//! The world: map, connected vehicles, background traffic, walkers, statics,
//! scenarios and physics, advanced one control tick at a time.
//!
//! A tick is one control period (default 0.1 s, 10 Hz) made of physics steps
//! (default 0.05 s). Connected vehicles hold their control over the tick;
//! background vehicles decide at the same rate; walkers and collisions are
//! updated every physics step. Everything is seeded and iterated in a fixed
//! order, so the same seed and setup give the same world bit for bit.

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::actors::traffic::{Behavior, TrafficVehicle, TrafficView};
use crate::actors::walker::{WalkMode, Walker, WalkerView};
use crate::actors::cav::Cav;
use crate::actors::{ActorClass, ActorRef, Control, ObjectState, VehicleParams, VehicleState};
use crate::criteria::Criteria;
use crate::geom::{Pose2, Rect, Vec2};
use crate::map::{JunctionControl, LaneId, Map, PropKind, WalkEdgeKind};
use crate::physics::{Physics, Shape};
use crate::route::Route;
use crate::rules::LaneIndex;
use crate::scenario::{ScenarioInstance, ScenarioSpec};
use crate::scoring::{EpisodeSummary, ScoringProtocol};


/// Background population (the paper's benchmark: 60 / 60 / 60, half of walkers breaking rules).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Density {
    pub vehicles: usize,
    pub pedestrians: usize,
    pub cyclists: usize,
    /// Share of pedestrians and cyclists that jaywalk and cross on red.
    pub rule_breaker_share: f64,
}

impl Default for Density {
    fn default() -> Self {
        Self { vehicles: 60, pedestrians: 60, cyclists: 60, rule_breaker_share: 0.5 }
    }
}

/// Simulation clock.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    /// Physics step, seconds.
    pub physics_dt_s: f64,
    /// Physics steps per control tick.
    pub steps_per_tick: u32,
}

impl Default for Timing {
    fn default() -> Self {
        Self { physics_dt_s: 0.05, steps_per_tick: 2 }
    }
}

impl Timing {
    pub fn tick_s(&self) -> f64 {
        self.physics_dt_s * self.steps_per_tick as f64
    }
}

/// Everything that defines an episode's world.
#[derive(Clone, Debug)]
pub struct WorldSetup {
    /// One route per connected vehicle; V_i starts at the beginning of route i.
    pub routes: Vec<Route>,
    pub scenarios: Vec<ScenarioSpec>,
    pub density: Density,
    pub timing: Timing,
    pub seed: u64,
    pub protocol: ScoringProtocol,
}

/// A building, prop or scenario obstacle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StaticObject {
    pub prop: Option<PropKind>,
    pub center: Vec2,
    pub heading: f64,
    /// Length along heading and width.
    pub size: [f64; 2],
}

/// Random streams, one per purpose, so adding draws in one does not shift the others.
#[derive(Clone, Debug)]
pub struct WorldRng {
    pub spawn: ChaCha8Rng,
    pub traffic: ChaCha8Rng,
    pub walkers: ChaCha8Rng,
    pub scenarios: ChaCha8Rng,
}

fn mix(seed: u64, stream: u64) -> u64 {
    use laco_common::rng::{GOLDEN_GAMMA, mix64};
    mix64(seed ^ stream.wrapping_mul(GOLDEN_GAMMA))
}

impl WorldRng {
    pub fn new(seed: u64) -> Self {
        Self {
            spawn: ChaCha8Rng::seed_from_u64(mix(seed, 1)),
            traffic: ChaCha8Rng::seed_from_u64(mix(seed, 2)),
            walkers: ChaCha8Rng::seed_from_u64(mix(seed, 3)),
            scenarios: ChaCha8Rng::seed_from_u64(mix(seed, 4)),
        }
    }
}

/// Errors of world construction.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error("a world needs at least one connected vehicle")]
    NoVehicles,
    #[error("scenario {index} ({kind}): {message}")]
    Scenario { index: usize, kind: String, message: String },
}

pub struct World {
    pub map: Arc<Map>,
    pub timing: Timing,
    pub time: f64,
    pub tick: u64,
    pub cavs: Vec<Cav>,
    pub vehicles: Vec<TrafficVehicle>,
    pub walkers: Vec<Walker>,
    pub statics: Vec<StaticObject>,
    pub scenarios: Vec<ScenarioInstance>,
    pub physics: Physics,
    pub rng: WorldRng,
    objects: Vec<ObjectState>,
    /// Position in `objects` of each connected vehicle, vehicle and walker.
    slots: [Vec<Option<usize>>; 3],
    index: LaneIndex,
    /// Places background traffic must not spawn in (CAV starts, scenario sites).
    keep_clear: Vec<(Vec2, f64)>,
}

impl World {
    pub fn new(map: Arc<Map>, setup: WorldSetup) -> Result<World, WorldError> {
        if setup.routes.is_empty() {
            return Err(WorldError::NoVehicles);
        }
        let mut world = World {
            map: map.clone(),
            timing: setup.timing,
            time: 0.0,
            tick: 0,
            cavs: Vec::new(),
            vehicles: Vec::new(),
            walkers: Vec::new(),
            statics: Vec::new(),
            scenarios: Vec::new(),
            physics: Physics::new(),
            rng: WorldRng::new(setup.seed),
            objects: Vec::new(),
            slots: [Vec::new(), Vec::new(), Vec::new()],
            index: LaneIndex::default(),
            keep_clear: Vec::new(),
        };
        for b in &map.buildings {
            world.add_static(None, b.center(), 0.0, [b.width(), b.height()]);
        }
        for p in &map.props {
            world.add_static(Some(p.kind), p.center, p.heading, p.size);
        }
        for (i, route) in setup.routes.into_iter().enumerate() {
            let s = &route.path;
            let pose = Pose2::new(s.start().x, s.start().y, s.heading_at(0.0));
            let params = VehicleParams::CAR;
            let collider = world.physics.insert(
                ActorRef::Cav(i as u32),
                Shape::Box { length: params.length, width: params.width },
                &pose,
                true,
            );
            world.keep_clear.push((pose.pos(), 35.0));
            world.cavs.push(Cav {
                id: i as u32,
                state: VehicleState::at(pose, 0.0),
                params,
                criteria: Criteria::new(&map, &route, setup.protocol.clone()),
                route,
                control: Control::STOP,
                collider,
                waiting_since: None,
            });
        }
        for (index, spec) in setup.scenarios.iter().enumerate() {
            let inst = crate::scenario::spawn(&mut world, spec).map_err(|message| WorldError::Scenario {
                index,
                kind: spec.kind_name().to_string(),
                message,
            })?;
            world.scenarios.push(inst);
        }
        world.spawn_background(&setup.density);
        world.refresh();
        Ok(world)
    }

    pub fn add_static(&mut self, prop: Option<PropKind>, center: Vec2, heading: f64, size: [f64; 2]) -> ActorRef {
        let id = ActorRef::Static(self.statics.len() as u32);
        self.physics.insert(id, Shape::Box { length: size[0], width: size[1] }, &Pose2::new(center.x, center.y, heading), false);
        self.statics.push(StaticObject { prop, center, heading, size });
        id
    }

    /// Adds a lane-following vehicle at arc length `s` of `lane`.
    pub fn add_vehicle(&mut self, lane: LaneId, s: f64, speed: f64, desired: f64, behavior: Behavior) -> ActorRef {
        let id = self.vehicles.len() as u32;
        let path = &self.map.lanes[lane].path;
        let p = path.point_at(s);
        let pose = Pose2::new(p.x, p.y, path.heading_at(s));
        let params = VehicleParams::CAR;
        let collider = self.physics.insert(
            ActorRef::Vehicle(id),
            Shape::Box { length: params.length, width: params.width },
            &pose,
            false,
        );
        let mut v = TrafficVehicle {
            id,
            state: VehicleState::at(pose, speed),
            params,
            lane,
            s,
            next: None,
            change: None,
            desired_speed: desired,
            last_change_t: -10.0,
            waiting_since: None,
            stop_served: false,
            committed: false,
            behavior,
            slow_since: None,
            threat: None,
            reason: "spawn",
            blocker: None,
            collider,
        };
        v.choose_next(&self.map, &mut self.rng.traffic);
        self.vehicles.push(v);
        ActorRef::Vehicle(id)
    }

    /// Adds a walker standing at `pos` (scenario walkers start idle).
    pub fn add_walker(&mut self, class: ActorClass, pos: Vec2, heading: f64, speed: f64, mode: WalkMode) -> ActorRef {
        let id = self.walkers.len() as u32;
        let shape = match class {
            ActorClass::Cyclist => Shape::Box { length: 1.8, width: 0.7 },
            _ => Shape::Disc { radius: 0.3 },
        };
        let collider = self.physics.insert(ActorRef::Walker(id), shape, &Pose2::new(pos.x, pos.y, heading), false);
        self.walkers.push(Walker {
            id,
            class,
            pos,
            heading,
            speed: 0.0,
            desired_speed: speed,
            rule_breaker: false,
            offset: 0.0,
            mode,
            next_jaywalk_t: f64::INFINITY,
            threat: None,
            collider,
        });
        ActorRef::Walker(id)
    }

    /// Puts connected vehicle `i` at `pose` with `speed` (tests, recorded replays, respawns).
    pub fn teleport_cav(&mut self, i: usize, pose: Pose2, speed: f64) {
        let cav = &mut self.cavs[i];
        cav.state = VehicleState::at(pose, speed);
        self.physics.set_pose(cav.collider, &pose);
        self.physics.detect();
        self.refresh();
    }

    /// Ends connected vehicle `i`'s route from outside (its agent crashed or timed out):
    /// it leaves the world and is scored with what it achieved.
    pub fn end_vehicle(&mut self, i: usize, termination: crate::scoring::Termination) {
        let Some(cav) = self.cavs.get_mut(i) else { return };
        if cav.active() {
            cav.criteria.end(Some(termination), self.time);
            self.physics.set_enabled(cav.collider, false);
            self.refresh();
        }
    }

    /// Keeps background traffic away from a place (scenario sites).
    pub fn keep_clear(&mut self, p: Vec2, radius: f64) {
        self.keep_clear.push((p, radius));
    }

    fn clear_of(&self, p: Vec2, extra: f64) -> bool {
        self.keep_clear.iter().all(|&(c, r)| (p - c).norm() > r + extra)
    }

    fn spawn_background(&mut self, density: &Density) {
        let map = self.map.clone();
        // Vehicles: candidate slots every 12 m on road lanes, shuffled.
        let mut slots: Vec<(LaneId, f64)> = Vec::new();
        for lane in map.lanes.iter().filter(|l| !l.is_junction()) {
            let len = lane.path.len();
            let mut s = 8.0;
            while s < len - 10.0 {
                slots.push((lane.id, s));
                s += 12.0;
            }
        }
        shuffle(&mut slots, &mut self.rng.spawn);
        let mut placed = 0;
        for (lane, s) in slots {
            if placed >= density.vehicles {
                break;
            }
            let p = map.lanes[lane].path.point_at(s);
            if !self.clear_of(p, 0.0) {
                continue;
            }
            let desired = map.speed_limit * (0.8 + 0.2 * self.rng.spawn.random::<f64>());
            self.add_vehicle(lane, s, 0.5 * desired, desired, Behavior::BACKGROUND);
            placed += 1;
        }
        // Walkers on sidewalk edges.
        let sidewalks: Vec<usize> = (0..map.walk.edges.len())
            .filter(|&e| matches!(map.walk.edges[e].kind, WalkEdgeKind::Sidewalk))
            .collect();
        let n_breakers = |n: usize| (n as f64 * density.rule_breaker_share).round() as usize;
        for (class, n, speed) in [
            (ActorClass::Pedestrian, density.pedestrians, (1.1, 1.6)),
            (ActorClass::Cyclist, density.cyclists, (3.5, 5.0)),
        ] {
            let breakers = n_breakers(n);
            for k in 0..n {
                let r = &mut self.rng.spawn;
                let edge = sidewalks[r.random_range(0..sidewalks.len())];
                let s = r.random::<f64>() * map.walk.edges[edge].len;
                let forward = r.random_bool(0.5);
                let offset = -1.2 + 1.5 * r.random::<f64>();
                let v = speed.0 + (speed.1 - speed.0) * r.random::<f64>();
                let jay = 10.0 + 60.0 * r.random::<f64>();
                let id = self.add_walker(class, map.walk.nodes[map.walk.edges[edge].a], 0.0, v, WalkMode::Edge { edge, forward, s });
                let ActorRef::Walker(w) = id else { continue };
                let w = &mut self.walkers[w as usize];
                w.offset = offset;
                w.rule_breaker = k < breakers;
                w.next_jaywalk_t = if w.rule_breaker { jay } else { f64::INFINITY };
                let along = if forward { s } else { map.walk.edges[edge].len - s };
                w.pos = map.walk.point(edge, along) + map.walk.edges[edge].outward * offset;
                let e = &map.walk.edges[edge];
                let d = map.walk.nodes[e.b] - map.walk.nodes[e.a];
                let d = if forward { d } else { -d };
                w.heading = d.y.atan2(d.x);
                let pose = w.pose();
                let h = w.collider;
                self.physics.set_pose(h, &pose);
            }
        }
    }

    /// All moving actors as others perceive them (connected vehicles first, then vehicles, then walkers).
    pub fn objects(&self) -> &[ObjectState] {
        &self.objects
    }

    /// Position of an actor in [`World::objects`] (statics and removed actors have none).
    pub fn object_index(&self, who: ActorRef) -> Option<usize> {
        let (k, i) = match who {
            ActorRef::Cav(i) => (0, i),
            ActorRef::Vehicle(i) => (1, i),
            ActorRef::Walker(i) => (2, i),
            ActorRef::Static(_) => return None,
        };
        self.slots[k].get(i as usize).copied().flatten()
    }

    pub fn lane_index(&self) -> &LaneIndex {
        &self.index
    }

    /// Whether every connected vehicle has finished its route.
    pub fn done(&self) -> bool {
        self.cavs.iter().all(|c| !c.active())
    }

    pub fn summaries(&self) -> Vec<EpisodeSummary> {
        self.cavs.iter().map(|c| c.summary()).collect()
    }

    /// Advances one control tick with one control per connected vehicle (missing ones brake).
    pub fn step(&mut self, controls: &[Control]) {
        for (i, cav) in self.cavs.iter_mut().enumerate() {
            cav.control = controls.get(i).copied().unwrap_or(Control::STOP).sanitized();
        }
        // Background vehicles decide once per tick.
        let map = self.map.clone();
        let mut decided = Vec::with_capacity(self.vehicles.len());
        {
            let view = TrafficView { map: &map, time: self.time, objects: &self.objects, index: &self.index };
            for v in &mut self.vehicles {
                decided.push(v.drive(&view));
            }
        }
        let dt = self.timing.physics_dt_s;
        for _ in 0..self.timing.steps_per_tick {
            let t_next = self.time + dt;
            for (v, c) in self.vehicles.iter_mut().zip(&decided) {
                v.state.step(&v.params, c, dt);
                self.physics.set_pose(v.collider, &v.state.pose);
            }
            {
                let view = WalkerView { map: &map, time: self.time, vehicles: &self.objects };
                for w in &mut self.walkers {
                    if w.is_down() {
                        continue;
                    }
                    w.step(&view, dt, &mut self.rng.walkers);
                    self.physics.set_pose(w.collider, &w.pose());
                }
            }
            let mut prev = Vec::with_capacity(self.cavs.len());
            for cav in &mut self.cavs {
                prev.push(cav.state.pose.pos());
                if cav.active() {
                    cav.state.step(&cav.params, &cav.control, dt);
                    self.physics.set_pose(cav.collider, &cav.state.pose);
                }
            }
            self.physics.detect();
            self.time = t_next;
            self.judge(&prev);
        }
        for v in &mut self.vehicles {
            if v.relocalize(&map, self.time) {
                v.choose_next(&map, &mut self.rng.traffic);
            }
        }
        self.unstick();
        self.tick += 1;
        let mut scenarios = std::mem::take(&mut self.scenarios);
        for s in &mut scenarios {
            crate::scenario::update(s, self);
        }
        self.scenarios = scenarios;
        self.refresh();
    }

    /// Criteria of every connected vehicle after a physics step.
    // Indexing: a collision mutates other actors of `self` while a vehicle is judged.
    #[allow(clippy::needless_range_loop)]
    fn judge(&mut self, prev: &[Vec2]) {
        let map = self.map.clone();
        for i in 0..self.cavs.len() {
            if !self.cavs[i].active() {
                continue;
            }
            let contacts: Vec<(ActorRef, ActorClass)> = self
                .physics
                .overlaps(self.cavs[i].collider)
                .into_iter()
                .filter_map(|who| self.class_of(who).map(|c| (who, c)))
                .collect();
            let pos = self.cavs[i].state.pose.pos();
            let hit = self.cavs[i].criteria.collisions(&contacts, self.time, pos);
            for who in hit {
                self.crash(i, who);
            }
            let cav = &mut self.cavs[i];
            let speed = cav.state.speed;
            cav.criteria.traffic_rules(&map, prev[i], pos, speed, self.time);
            cav.criteria.lane_keeping(&map, &cav.route, pos, (pos - prev[i]).norm());
            cav.criteria.progress(&cav.route, pos, speed, self.time);
            if !cav.active() {
                // Finished vehicles leave the world.
                self.physics.set_enabled(cav.collider, false);
            }
        }
    }

    fn class_of(&self, who: ActorRef) -> Option<ActorClass> {
        match who {
            ActorRef::Cav(i) => self.cavs.get(i as usize).filter(|c| c.active()).map(|_| ActorClass::Vehicle),
            ActorRef::Vehicle(_) => Some(ActorClass::Vehicle),
            ActorRef::Walker(i) => self.walkers.get(i as usize).map(|w| w.class),
            ActorRef::Static(_) => Some(ActorClass::Static),
        }
    }

    /// Consequences of a collision: the connected vehicle stops dead; a walker it hits
    /// is knocked down; a background vehicle it hits stops and is towed away.
    fn crash(&mut self, cav: usize, who: ActorRef) {
        self.cavs[cav].state.speed = 0.0;
        match who {
            ActorRef::Walker(w) => {
                if let Some(w) = self.walkers.get_mut(w as usize) {
                    w.mode = WalkMode::Down;
                    w.speed = 0.0;
                    self.physics.set_enabled(w.collider, false);
                }
            }
            ActorRef::Vehicle(v) => {
                if let Some(v) = self.vehicles.get_mut(v as usize) {
                    v.state.speed = 0.0;
                    v.behavior.parked = true;
                    v.slow_since = Some(self.time - 1e3);
                }
            }
            ActorRef::Cav(_) | ActorRef::Static(_) => {}
        }
    }

    /// Background vehicles stuck for long (or wrecked) are moved to a free lane far from every CAV.
    fn unstick(&mut self) {
        let map = self.map.clone();
        for i in 0..self.vehicles.len() {
            let v = &mut self.vehicles[i];
            if v.behavior != Behavior::BACKGROUND && !(v.behavior.parked && v.slow_since.is_some()) {
                continue;
            }
            if v.state.speed < 0.3 {
                v.slow_since.get_or_insert(self.time);
            } else {
                v.slow_since = None;
            }
            let stuck = v.slow_since.is_some_and(|t| self.time - t > 90.0);
            if !stuck {
                continue;
            }
            // Pick a slot with no vehicle within 15 m and no CAV within 60 m.
            for _ in 0..20 {
                let lane = map.lanes[self.rng.traffic.random_range(0..map.lanes.len())].id;
                if map.lanes[lane].is_junction() {
                    continue;
                }
                let len = map.lanes[lane].path.len();
                let s = 8.0 + (len - 18.0).max(0.0) * self.rng.traffic.random::<f64>();
                let p = map.lanes[lane].path.point_at(s);
                let far = self.cavs.iter().all(|c| (c.state.pose.pos() - p).norm() > 60.0);
                let free = self.objects.iter().all(|o| o.class != ActorClass::Vehicle || (o.pos() - p).norm() > 15.0);
                if far && free {
                    let v = &mut self.vehicles[i];
                    let pose = Pose2::new(p.x, p.y, map.lanes[lane].path.heading_at(s));
                    v.state = VehicleState::at(pose, 0.0);
                    v.lane = lane;
                    v.s = s;
                    v.change = None;
                    v.committed = false;
                    v.stop_served = false;
                    v.waiting_since = None;
                    v.slow_since = None;
                    v.behavior = Behavior::BACKGROUND;
                    v.choose_next(&map, &mut self.rng.traffic);
                    self.physics.set_pose(v.collider, &pose);
                    break;
                }
            }
        }
    }

    /// Rebuilds the object snapshot and the lane index.
    fn refresh(&mut self) {
        let map = self.map.clone();
        let mut objects = Vec::with_capacity(self.cavs.len() + self.vehicles.len() + self.walkers.len());
        let mut second: Vec<Option<(LaneId, f64)>> = Vec::with_capacity(objects.capacity());
        for i in 0..self.cavs.len() {
            if !self.cavs[i].active() {
                continue;
            }
            let (lane, intent) = self.cav_lane(i);
            let cav = &mut self.cavs[i];
            // All-way-stop queueing: stopped right at a stop-sign line.
            let at_stop = lane.and_then(|(l, s)| {
                let ln = &map.lanes[l];
                let app = ln.approach?;
                (app.control == JunctionControl::Stop && ln.path.len() - s - 0.5 * cav.params.length < crate::rules::AT_STOP_LINE_M).then_some(())
            });
            if at_stop.is_some() && cav.state.speed < crate::actors::traffic::STOPPED_MPS {
                cav.waiting_since.get_or_insert(self.time);
            } else if at_stop.is_none() {
                cav.waiting_since = None;
            }
            let v = cav.state.velocity();
            objects.push(ObjectState {
                id: cav.actor(),
                class: ActorClass::Vehicle,
                pose: cav.state.pose,
                velocity: [v.x, v.y],
                size: [cav.params.length, cav.params.width],
                lane,
                intent,
                hazard_lights: false,
                waiting_since: cav.waiting_since,
                threat: None,
                kerb_m: None,
            });
            second.push(None);
        }
        for v in &self.vehicles {
            objects.push(v.object(&map));
            second.push(v.second_lane());
        }
        for w in &self.walkers {
            if !w.is_down() {
                objects.push(w.object(&map));
                second.push(None);
            }
        }
        self.index = LaneIndex::build(&map, &objects, |k| second[k]);
        let mut slots = [vec![None; self.cavs.len()], vec![None; self.vehicles.len()], vec![None; self.walkers.len()]];
        for (k, o) in objects.iter().enumerate() {
            match o.id {
                ActorRef::Cav(i) => slots[0][i as usize] = Some(k),
                ActorRef::Vehicle(i) => slots[1][i as usize] = Some(k),
                ActorRef::Walker(i) => slots[2][i as usize] = Some(k),
                ActorRef::Static(_) => {}
            }
        }
        self.slots = slots;
        self.objects = objects;
    }

    /// A connected vehicle's lane (from its route when on it, else from the map) and its next connector.
    fn cav_lane(&self, i: usize) -> (Option<(LaneId, f64)>, Option<LaneId>) {
        let cav = &self.cavs[i];
        let pos = cav.state.pose.pos();
        let route = &cav.route;
        let pr = route.path.project_window(pos, cav.criteria.traversed - 5.0, cav.criteria.traversed + 15.0);
        let intent = route.next_junction(pr.s).map(|j| j.connector);
        if pr.distance < 0.8 * self.map.lane_width {
            let piece = route.piece_at(pr.s);
            let lane_s = piece.lane_s0 + (pr.s - piece.s0);
            return (Some((piece.lane, lane_s)), intent);
        }
        match self.map.road_lane_at(pos) {
            Some(l) => {
                let s = self.map.lanes[l].path.project(pos).s;
                (Some((l, s)), None)
            }
            None => (None, None),
        }
    }

    /// The axis-aligned box of the statics, for rendering.
    pub fn static_rect(&self, i: usize) -> Rect {
        let o = &self.statics[i];
        let h = crate::geom::v2(o.size[0], o.size[1]) * 0.5;
        let (c, s) = (o.heading.cos().abs(), o.heading.sin().abs());
        let hx = c * h.x + s * h.y;
        let hy = s * h.x + c * h.y;
        Rect::new(o.center.x - hx, o.center.y - hy, o.center.x + hx, o.center.y + hy)
    }
}

fn shuffle<T>(v: &mut [T], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.random_range(0..=i);
        v.swap(i, j);
    }
}

/// What scenarios need of the world (`scenario` knows the trait, not the world).
impl crate::scenario::Stage for World {
    fn map(&self) -> &Map {
        &self.map
    }

    fn time(&self) -> f64 {
        self.time
    }

    fn cavs(&self) -> &[Cav] {
        &self.cavs
    }

    fn cav_mut(&mut self, v: usize) -> Option<&mut Cav> {
        self.cavs.get_mut(v)
    }

    fn vehicle_mut(&mut self, i: usize) -> Option<&mut TrafficVehicle> {
        self.vehicles.get_mut(i)
    }

    fn walker_mut(&mut self, i: usize) -> Option<&mut Walker> {
        self.walkers.get_mut(i)
    }

    fn add_vehicle(&mut self, lane: LaneId, s: f64, speed: f64, desired: f64, behavior: Behavior) -> ActorRef {
        World::add_vehicle(self, lane, s, speed, desired, behavior)
    }

    fn add_static(&mut self, prop: Option<PropKind>, center: Vec2, heading: f64, size: [f64; 2]) -> ActorRef {
        World::add_static(self, prop, center, heading, size)
    }

    fn add_walker(&mut self, class: ActorClass, pos: Vec2, heading: f64, speed: f64, mode: WalkMode) -> ActorRef {
        World::add_walker(self, class, pos, heading, speed, mode)
    }

    fn keep_clear(&mut self, p: Vec2, radius: f64) {
        World::keep_clear(self, p, radius)
    }

    fn set_signal_offset(&mut self, node: usize, offset_s: f64) {
        std::sync::Arc::make_mut(&mut self.map).junctions[node].signal_offset_s = offset_s;
    }
}
