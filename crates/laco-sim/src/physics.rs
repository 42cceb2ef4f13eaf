//! rapier2d holds every actor and static object: it detects collisions of the
//! connected vehicles and answers the sensors' ray casts, so occlusion is real
//! geometry.
//!
//! Actors move kinematically (their own models integrate them); rapier runs
//! collision detection only ([`CollisionPipeline`]). Colliders of connected
//! vehicles are sensors interacting with everything; all other colliders only
//! interact with them, so background actors never cost a narrow-phase pair.

use rapier2d::prelude::*;

use crate::actors::ActorRef;
use crate::geom::{Pose2, Vec2};

const CAV_GROUP: Group = Group::GROUP_1;
const OTHER_GROUP: Group = Group::GROUP_2;

/// The shape of an actor or object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Full length (along heading) and width.
    Box { length: f64, width: f64 },
    Disc { radius: f64 },
}

pub struct Physics {
    bodies: RigidBodySet,
    colliders: ColliderSet,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    islands: IslandManager,
    pipeline: CollisionPipeline,
}

impl Default for Physics {
    fn default() -> Self {
        Self::new()
    }
}

fn pose(p: &Pose2) -> Pose {
    Pose::new(Vector::new(p.x as f32, p.y as f32), p.yaw as f32)
}

impl Physics {
    pub fn new() -> Self {
        Self {
            bodies: RigidBodySet::new(),
            colliders: ColliderSet::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            islands: IslandManager::new(),
            pipeline: CollisionPipeline::new(),
        }
    }

    /// Adds a collider for `who` at `at`; `cav` colliders detect collisions with everything.
    pub fn insert(&mut self, who: ActorRef, shape: Shape, at: &Pose2, cav: bool) -> ColliderHandle {
        let builder = match shape {
            Shape::Box { length, width } => ColliderBuilder::cuboid((length / 2.0) as f32, (width / 2.0) as f32),
            Shape::Disc { radius } => ColliderBuilder::ball(radius as f32),
        };
        let builder = builder.position(pose(at)).user_data(who.encode());
        let builder = if cav {
            builder
                .sensor(true)
                .active_collision_types(ActiveCollisionTypes::all())
                .collision_groups(InteractionGroups::new(CAV_GROUP, Group::ALL, InteractionTestMode::And))
        } else {
            builder.collision_groups(InteractionGroups::new(OTHER_GROUP, CAV_GROUP, InteractionTestMode::And))
        };
        self.colliders.insert(builder.build())
    }

    pub fn set_pose(&mut self, h: ColliderHandle, at: &Pose2) {
        if let Some(c) = self.colliders.get_mut(h) {
            c.set_position(pose(at));
        }
    }

    /// Takes an actor out of the world (finished route, knocked-down pedestrian).
    pub fn set_enabled(&mut self, h: ColliderHandle, enabled: bool) {
        if let Some(c) = self.colliders.get_mut(h) {
            if c.is_enabled() != enabled {
                c.set_enabled(enabled);
            }
        }
    }

    /// Runs collision detection for the current poses.
    pub fn detect(&mut self) {
        self.pipeline.step(
            0.0,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &(),
            &(),
        );
    }

    /// Everything the collider of a connected vehicle overlaps now, sorted.
    pub fn overlaps(&self, h: ColliderHandle) -> Vec<ActorRef> {
        let mut out: Vec<ActorRef> = self
            .narrow_phase
            .intersection_pairs_with(h)
            .filter(|&(_, _, hit)| hit)
            .filter_map(|(a, b, _)| {
                let other = if a == h { b } else { a };
                self.colliders.get(other).and_then(|c| ActorRef::decode(c.user_data))
            })
            .collect();
        out.sort();
        out.dedup();
        out
    }

    /// The first thing a ray from `origin` along unit `dir` hits within `max_range`,
    /// ignoring the collider `exclude` (the sensor's own vehicle).
    pub fn cast_ray(&self, origin: Vec2, dir: Vec2, max_range: f64, exclude: Option<ColliderHandle>) -> Option<(ActorRef, f64)> {
        let mut filter = QueryFilter::default();
        if let Some(h) = exclude {
            filter = filter.exclude_collider(h);
        }
        let qp = self.broad_phase.as_query_pipeline(self.narrow_phase.query_dispatcher(), &self.bodies, &self.colliders, filter);
        let ray = Ray::new(Vector::new(origin.x as f32, origin.y as f32), Vector::new(dir.x as f32, dir.y as f32));
        let (h, toi) = qp.cast_ray(&ray, max_range as f32, true)?;
        let who = ActorRef::decode(self.colliders.get(h)?.user_data)?;
        Some((who, toi as f64))
    }

    pub fn collider_count(&self) -> usize {
        self.colliders.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_stop_at_the_first_object_and_skip_the_excluded_one() {
        let mut ph = Physics::new();
        let me = ph.insert(ActorRef::Cav(0), Shape::Box { length: 4.0, width: 2.0 }, &Pose2::new(0.0, 0.0, 0.0), true);
        ph.insert(ActorRef::Static(0), Shape::Box { length: 2.0, width: 2.0 }, &Pose2::new(10.0, 0.0, 0.0), false);
        ph.insert(ActorRef::Walker(3), Shape::Disc { radius: 0.3 }, &Pose2::new(20.0, 0.0, 0.0), false);
        ph.detect();
        let hit = ph.cast_ray(Vec2::new(0.0, 0.0), Vec2::new(1.0, 0.0), 50.0, Some(me)).unwrap();
        assert_eq!(hit.0, ActorRef::Static(0));
        assert!((hit.1 - 9.0).abs() < 1e-4);
        assert!(ph.cast_ray(Vec2::new(0.0, 0.0), Vec2::new(0.0, 1.0), 50.0, Some(me)).is_none());
    }

    #[test]
    fn overlaps_are_reported_for_connected_vehicles_only() {
        let mut ph = Physics::new();
        let cav = ph.insert(ActorRef::Cav(0), Shape::Box { length: 4.0, width: 2.0 }, &Pose2::new(0.0, 0.0, 0.0), true);
        let ped = ph.insert(ActorRef::Walker(1), Shape::Disc { radius: 0.3 }, &Pose2::new(30.0, 0.0, 0.0), false);
        let v = ph.insert(ActorRef::Vehicle(2), Shape::Box { length: 4.0, width: 2.0 }, &Pose2::new(30.0, 0.5, 0.0), false);
        ph.detect();
        assert!(ph.overlaps(cav).is_empty());
        assert!(ph.overlaps(v).is_empty(), "background actors do not interact with each other");
        ph.set_pose(ped, &Pose2::new(2.1, 0.0, 0.0));
        ph.detect();
        assert_eq!(ph.overlaps(cav), vec![ActorRef::Walker(1)]);
        ph.set_enabled(ped, false);
        ph.detect();
        assert!(ph.overlaps(cav).is_empty());
    }
}
