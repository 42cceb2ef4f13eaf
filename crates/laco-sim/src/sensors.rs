//! Sensors: camera-like ray fans cast through rapier's query pipeline, so
//! buildings, props and other road users occlude what lies behind them.
//!
//! A rig is a set of cameras (field of view, rays, range, mounting yaw). Each
//! ray returns the class, range and velocity of the first thing it hits.
//! Rays are grouped into **patch tokens** of `rays_per_token` adjacent rays
//! (the default front camera: 256 rays → 64 tokens).
//!
//! # Token feature layout
//! For a patch of R rays, `token_dim(R) = 3 + 7 R + 3` floats:
//!
//! | index | feature |
//! |---|---|
//! | 0, 1 | cos, sin of the patch's centre bearing in the ego frame (x forward, y left) |
//! | 2 | camera index / number of cameras |
//! | 3 + 7r + 0 | ray r: range / max range (1 when nothing is hit) |
//! | 3 + 7r + 1..=4 | ray r: one-hot class: static, vehicle, pedestrian, cyclist (all 0 when nothing is hit) |
//! | 3 + 7r + 5, 6 | ray r: hit object's velocity in the ego frame / 10 m/s |
//! | 3 + 7R + 0 | nearest range in the patch / max range |
//! | 3 + 7R + 1, 2 | nearest hit point in the ego frame / max range (x, y) |
//!
//! Everything is in the ego frame; the observation carries the ego's world pose,
//! so a consumer can map a token into the world frame (the model issue decides how).

use serde::{Deserialize, Serialize};

use crate::actors::{ActorClass, ActorRef, ObjectState};
use crate::geom::{Pose2, Vec2, dir, wrap_angle};
use crate::map::LightState;
use crate::physics::Physics;

/// One camera of a rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Mounting yaw relative to the vehicle's heading, degrees (counter-clockwise).
    #[serde(default)]
    pub yaw_deg: f64,
    pub fov_deg: f64,
    pub rays: usize,
    pub range_m: f64,
}

/// A sensor rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigSpec {
    pub name: String,
    pub cameras: Vec<CameraSpec>,
    #[serde(default = "default_rays_per_token")]
    pub rays_per_token: usize,
    /// Sensor origin, metres ahead of the vehicle's centre.
    #[serde(default)]
    pub mount_forward_m: f64,
}

fn default_rays_per_token() -> usize {
    4
}

/// Floats per token for `rays_per_token` rays.
pub const fn token_dim(rays_per_token: usize) -> usize {
    3 + 7 * rays_per_token + 3
}

/// Feature dimension of the default rigs' tokens (4 rays per token).
pub const TOKEN_DIM: usize = token_dim(4);

impl RigSpec {
    /// A front camera: 120° field of view, 256 rays (0.47° apart), 60 m: 64 tokens.
    pub fn front() -> Self {
        Self {
            name: "front".into(),
            cameras: vec![CameraSpec { yaw_deg: 0.0, fov_deg: 120.0, rays: 256, range_m: 60.0 }],
            rays_per_token: 4,
            mount_forward_m: 1.2,
        }
    }

    /// Six surround cameras (front, front-left, back-left, back, back-right, front-right), 60° each, 64 rays: 96 tokens.
    pub fn surround6() -> Self {
        let cams = [0.0, 60.0, 120.0, 180.0, -120.0, -60.0]
            .into_iter()
            .map(|y| CameraSpec { yaw_deg: y, fov_deg: 60.0, rays: 64, range_m: 50.0 })
            .collect();
        Self { name: "surround6".into(), cameras: cams, rays_per_token: 4, mount_forward_m: 0.0 }
    }

    /// A 360° lidar-like fan: 360 rays, 1° apart, 50 m: 90 tokens.
    pub fn lidar360() -> Self {
        Self {
            name: "lidar360".into(),
            cameras: vec![CameraSpec { yaw_deg: 0.0, fov_deg: 360.0, rays: 360, range_m: 50.0 }],
            rays_per_token: 4,
            mount_forward_m: 0.0,
        }
    }

    /// A built-in rig by name: `front`, `surround6`, `lidar360`.
    pub fn named(name: &str) -> Option<Self> {
        match name {
            "front" => Some(Self::front()),
            "surround6" => Some(Self::surround6()),
            "lidar360" => Some(Self::lidar360()),
            _ => None,
        }
    }

    pub const NAMES: [&'static str; 3] = ["front", "surround6", "lidar360"];

    pub fn total_rays(&self) -> usize {
        self.cameras.iter().map(|c| c.rays).sum()
    }

    /// Tokens produced per frame.
    pub fn tokens(&self) -> usize {
        self.cameras.iter().map(|c| c.rays.div_ceil(self.rays_per_token.max(1))).sum()
    }

    pub fn max_range(&self) -> f64 {
        self.cameras.iter().map(|c| c.range_m).fold(0.0, f64::max)
    }

    /// Checks the rig; returns the field at fault and what is wrong.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.cameras.is_empty() {
            return Err(("cameras".into(), "a rig needs at least one camera".into()));
        }
        if self.rays_per_token == 0 {
            return Err(("rays_per_token".into(), "must be at least 1".into()));
        }
        for (k, c) in self.cameras.iter().enumerate() {
            if !(c.fov_deg > 0.0 && c.fov_deg <= 360.0) {
                return Err((format!("cameras[{k}].fov_deg"), "must be in (0, 360]".into()));
            }
            if c.rays == 0 || c.rays > 4096 {
                return Err((format!("cameras[{k}].rays"), "must be 1 to 4096".into()));
            }
            if !(c.range_m > 0.0 && c.range_m <= 500.0) {
                return Err((format!("cameras[{k}].range_m"), "must be in (0, 500]".into()));
            }
        }
        Ok(())
    }

    /// Whether a bearing (ego frame, rad) falls in some camera's field of view.
    pub fn covers(&self, bearing: f64) -> bool {
        self.cameras.iter().any(|c| wrap_angle(bearing - c.yaw_deg.to_radians()).abs() <= 0.5 * c.fov_deg.to_radians())
    }
}

/// What a ray hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u8)]
pub enum HitClass {
    None = 0,
    Static = 1,
    Vehicle = 2,
    Pedestrian = 3,
    Cyclist = 4,
}

impl From<ActorClass> for HitClass {
    fn from(c: ActorClass) -> Self {
        match c {
            ActorClass::Static => HitClass::Static,
            ActorClass::Vehicle => HitClass::Vehicle,
            ActorClass::Pedestrian => HitClass::Pedestrian,
            ActorClass::Cyclist => HitClass::Cyclist,
        }
    }
}

/// One ray's return.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RayHit {
    pub camera: u8,
    /// Bearing in the ego frame, rad.
    pub bearing: f32,
    pub class: HitClass,
    /// Range to the hit, or the camera's range when nothing was hit.
    pub range: f32,
    /// Velocity of the hit object in the ego frame, m/s.
    pub velocity: [f32; 2],
    /// The object hit (for tooling and labels; drivers use `detections`).
    pub actor: Option<ActorRef>,
}

/// A traffic light seen by the sensor: the one governing the ego's approach.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LightObs {
    pub state: LightState,
    /// Distance along the route to the stop line.
    pub distance_m: f64,
}

/// Patch tokens, row-major `n × dim`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tokens {
    pub n: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Tokens {
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
}

/// One frame of a rig.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SensorFrame {
    pub rays: Vec<RayHit>,
    pub tokens: Tokens,
    /// Objects at least one ray hit, with what can be observed of them (no intent, no ground-truth threat).
    pub detections: Vec<ObjectState>,
    pub light: Option<LightObs>,
}

/// Casts the rig from `pose` (excluding the own collider) and builds the frame.
/// `objects` gives the state of hit actors; statics are not listed there.
pub fn capture(
    rig: &RigSpec,
    pose: &Pose2,
    physics: &Physics,
    own: Option<rapier2d::prelude::ColliderHandle>,
    objects: &[ObjectState],
    lookup: impl Fn(ActorRef) -> Option<usize>,
) -> SensorFrame {
    let origin = pose.pos() + pose.forward() * rig.mount_forward_m;
    let mut rays = Vec::with_capacity(rig.total_rays());
    let mut seen: Vec<usize> = Vec::new();
    for (ci, cam) in rig.cameras.iter().enumerate() {
        let fov = cam.fov_deg.to_radians();
        let full = cam.fov_deg >= 359.999;
        for k in 0..cam.rays {
            // Rays sweep from the camera's left edge to its right edge (left is positive bearing).
            let u = if full { k as f64 / cam.rays as f64 } else { (k as f64 + 0.5) / cam.rays as f64 };
            let bearing = wrap_angle(cam.yaw_deg.to_radians() + 0.5 * fov - u * fov);
            let d = dir(pose.yaw + bearing);
            let hit = physics.cast_ray(origin, d, cam.range_m, own);
            let mut r = RayHit {
                camera: ci as u8,
                bearing: bearing as f32,
                class: HitClass::None,
                range: cam.range_m as f32,
                velocity: [0.0, 0.0],
                actor: None,
            };
            if let Some((who, toi)) = hit {
                r.range = toi as f32;
                r.actor = Some(who);
                match who {
                    ActorRef::Static(_) => r.class = HitClass::Static,
                    _ => {
                        if let Some(i) = lookup(who) {
                            let o = &objects[i];
                            r.class = o.class.into();
                            let v = pose.dir_to_local(o.vel());
                            r.velocity = [v.x as f32, v.y as f32];
                            if !seen.contains(&i) {
                                seen.push(i);
                            }
                        }
                    }
                }
            }
            rays.push(r);
        }
    }
    seen.sort_unstable();
    let detections = seen
        .into_iter()
        .map(|i| ObjectState { intent: None, threat: None, ..objects[i] })
        .collect();
    let tokens = tokenize(rig, &rays);
    SensorFrame { rays, tokens, detections, light: None }
}

/// Groups rays into patch tokens (layout in the module docs).
pub fn tokenize(rig: &RigSpec, rays: &[RayHit]) -> Tokens {
    let r = rig.rays_per_token.max(1);
    let dim = token_dim(r);
    let max_range = rig.max_range().max(1e-6) as f32;
    let n_cams = rig.cameras.len().max(1) as f32;
    let mut data = Vec::with_capacity(rig.tokens() * dim);
    let mut n = 0;
    let mut start = 0;
    for (ci, cam) in rig.cameras.iter().enumerate() {
        let cam_rays = &rays[start..(start + cam.rays).min(rays.len())];
        start += cam.rays;
        for patch in cam_rays.chunks(r) {
            let mut tok = vec![0.0f32; dim];
            // Centre bearing as the circular mean of the patch's rays.
            let (sx, sy) = patch.iter().fold((0.0f32, 0.0f32), |(x, y), h| (x + h.bearing.cos(), y + h.bearing.sin()));
            let b = sy.atan2(sx);
            tok[0] = b.cos();
            tok[1] = b.sin();
            tok[2] = ci as f32 / n_cams;
            let mut nearest: Option<&RayHit> = None;
            for (k, h) in patch.iter().enumerate() {
                let o = 3 + 7 * k;
                tok[o] = (h.range / max_range).min(1.0);
                if let Some(slot) = match h.class {
                    HitClass::None => None,
                    HitClass::Static => Some(1),
                    HitClass::Vehicle => Some(2),
                    HitClass::Pedestrian => Some(3),
                    HitClass::Cyclist => Some(4),
                } {
                    tok[o + slot] = 1.0;
                    if nearest.is_none_or(|m| h.range < m.range) {
                        nearest = Some(h);
                    }
                }
                tok[o + 5] = h.velocity[0] / 10.0;
                tok[o + 6] = h.velocity[1] / 10.0;
            }
            let o = 3 + 7 * r;
            match nearest {
                Some(h) => {
                    tok[o] = (h.range / max_range).min(1.0);
                    tok[o + 1] = h.range * h.bearing.cos() / max_range;
                    tok[o + 2] = h.range * h.bearing.sin() / max_range;
                }
                None => tok[o] = 1.0,
            }
            data.extend_from_slice(&tok);
            n += 1;
        }
    }
    Tokens { n, dim, data }
}

/// Whether the straight line from `from` to `to` is free of obstacles (for lights and signs).
pub fn line_of_sight(physics: &Physics, from: Vec2, to: Vec2, own: Option<rapier2d::prelude::ColliderHandle>) -> bool {
    let d = to - from;
    let dist = d.norm();
    if dist < 1e-6 {
        return true;
    }
    match physics.cast_ray(from, d / dist, dist, own) {
        Some((_, toi)) => toi >= dist - 0.3,
        None => true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_rigs_have_enough_tokens() {
        assert_eq!(RigSpec::front().tokens(), 64);
        assert_eq!(RigSpec::surround6().tokens(), 96);
        assert_eq!(RigSpec::lidar360().tokens(), 90);
        for name in RigSpec::NAMES {
            let rig = RigSpec::named(name).unwrap();
            assert!(rig.validate().is_ok());
            assert!(rig.tokens() >= 64);
        }
        assert!(RigSpec::front().covers(0.9) && !RigSpec::front().covers(1.2));
    }

    #[test]
    fn tokens_follow_the_documented_layout() {
        let rig = RigSpec { name: "t".into(), cameras: vec![CameraSpec { yaw_deg: 0.0, fov_deg: 40.0, rays: 8, range_m: 50.0 }], rays_per_token: 4, mount_forward_m: 0.0 };
        let mut rays: Vec<RayHit> = (0..8)
            .map(|k| RayHit { camera: 0, bearing: (0.3 - 0.1 * k as f64) as f32, class: HitClass::None, range: 50.0, velocity: [0.0; 2], actor: None })
            .collect();
        rays[5].class = HitClass::Pedestrian;
        rays[5].range = 10.0;
        rays[5].velocity = [0.0, 2.0];
        let t = tokenize(&rig, &rays);
        assert_eq!((t.n, t.dim), (2, TOKEN_DIM));
        let row = t.row(1);
        let o = 3 + 7;
        assert!((row[o] - 0.2).abs() < 1e-6);
        assert_eq!(row[o + 3], 1.0, "pedestrian one-hot");
        assert!((row[o + 6] - 0.2).abs() < 1e-6);
        assert!((row[3 + 28] - 0.2).abs() < 1e-6);
        assert_eq!(t.row(0)[3 + 28], 1.0, "empty patch: nearest at max range");
    }
}
