//! Vehicle dynamics: a kinematic bicycle model driven by CARLA-style controls,
//! and the low-level tracking controller every driver uses to produce them.

use serde::{Deserialize, Serialize};

use crate::geom::{Pose2, Vec2, dir, wrap_angle};

/// A control command, as in CARLA: `steer` in [-1, 1] (positive steers right),
/// `throttle` and `brake` in [0, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Control {
    pub steer: f64,
    pub throttle: f64,
    pub brake: f64,
}

impl Control {
    /// Full brake, wheels straight.
    pub const STOP: Control = Control { steer: 0.0, throttle: 0.0, brake: 1.0 };

    /// The command with every field clamped into its range; non-finite values become 0
    /// (a driver that outputs NaN gets no throttle rather than a corrupted world).
    pub fn sanitized(self) -> Control {
        let f = |v: f64, lo: f64, hi: f64| if v.is_finite() { v.clamp(lo, hi) } else { 0.0 };
        Control { steer: f(self.steer, -1.0, 1.0), throttle: f(self.throttle, 0.0, 1.0), brake: f(self.brake, 0.0, 1.0) }
    }
}

/// Physical limits of a vehicle.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VehicleParams {
    pub length: f64,
    pub width: f64,
    pub wheelbase: f64,
    /// Maximum road-wheel angle, rad.
    pub max_steer: f64,
    /// How fast the wheels can turn, rad/s.
    pub steer_rate: f64,
    /// Acceleration at full throttle from standstill, m/s².
    pub max_accel: f64,
    /// Deceleration at full brake, m/s².
    pub max_brake: f64,
    /// Speed at which full throttle no longer accelerates, m/s.
    pub top_speed: f64,
}

impl VehicleParams {
    /// A mid-size car (CARLA's Lincoln MKZ, roughly).
    pub const CAR: VehicleParams = VehicleParams {
        length: 4.6,
        width: 2.0,
        wheelbase: 2.9,
        max_steer: 0.6,
        steer_rate: 1.6,
        max_accel: 3.5,
        max_brake: 8.0,
        top_speed: 20.0,
    };
    /// A bicycle: light, slow, agile.
    pub const BICYCLE: VehicleParams = VehicleParams {
        length: 1.8,
        width: 0.7,
        wheelbase: 1.1,
        max_steer: 0.7,
        steer_rate: 2.5,
        max_accel: 1.5,
        max_brake: 4.0,
        top_speed: 8.0,
    };
    /// Rolling resistance, m/s².
    pub const ROLLING: f64 = 0.15;
}

/// The state integrated by the bicycle model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    /// Pose of the vehicle's centre.
    pub pose: Pose2,
    /// Forward speed, m/s (never negative: no reverse gear).
    pub speed: f64,
    /// Road-wheel angle, rad, counter-clockwise positive.
    pub steer: f64,
}

impl VehicleState {
    pub fn at(pose: Pose2, speed: f64) -> Self {
        Self { pose, speed, steer: 0.0 }
    }

    /// Velocity of the centre in the world frame.
    pub fn velocity(&self) -> Vec2 {
        dir(self.pose.yaw) * self.speed
    }

    /// Longitudinal acceleration a control produces at the current speed.
    pub fn acceleration(&self, p: &VehicleParams, c: &Control) -> f64 {
        let drive = c.throttle * p.max_accel * (1.0 - self.speed / p.top_speed).max(0.0);
        let rolling = if self.speed > 0.0 { VehicleParams::ROLLING } else { 0.0 };
        drive - c.brake * p.max_brake - rolling
    }

    /// One step of the kinematic bicycle model about the centre of the wheelbase:
    /// β = atan(½ tan δ), ψ' = v sin β / (L/2) (reference-facts.md).
    pub fn step(&mut self, p: &VehicleParams, c: &Control, dt: f64) {
        let c = c.sanitized();
        let target = -c.steer * p.max_steer;
        let max_d = p.steer_rate * dt;
        self.steer += (target - self.steer).clamp(-max_d, max_d);
        let a = self.acceleration(p, &c);
        let v0 = self.speed;
        let v1 = (v0 + a * dt).max(0.0);
        let v = 0.5 * (v0 + v1);
        let beta = (0.5 * self.steer.tan()).atan();
        let yaw_rate = v * beta.sin() / (0.5 * p.wheelbase);
        let mid_yaw = self.pose.yaw + 0.5 * yaw_rate * dt;
        self.pose.x += v * (mid_yaw + beta).cos() * dt;
        self.pose.y += v * (mid_yaw + beta).sin() * dt;
        self.pose.yaw = wrap_angle(self.pose.yaw + yaw_rate * dt);
        self.speed = v1;
    }
}

/// Steering command that points the vehicle at `target` (pure pursuit, from the rear axle).
pub fn pure_pursuit(state: &VehicleState, p: &VehicleParams, target: Vec2) -> f64 {
    let rear = state.pose.pos() - dir(state.pose.yaw) * (0.5 * p.wheelbase);
    let local = Pose2::new(rear.x, rear.y, state.pose.yaw).to_local(target);
    let ld2 = local.norm_squared().max(1.0);
    let delta = (2.0 * p.wheelbase * local.y / ld2).atan();
    (-delta / p.max_steer).clamp(-1.0, 1.0)
}

/// Throttle and brake that produce acceleration `a` at the current speed, as closely as the limits allow.
pub fn pedals_for(state: &VehicleState, p: &VehicleParams, a: f64) -> (f64, f64) {
    let rolling = if state.speed > 0.0 { VehicleParams::ROLLING } else { 0.0 };
    if a > -rolling {
        let gain = p.max_accel * (1.0 - state.speed / p.top_speed).max(0.05);
        (((a + rolling) / gain).clamp(0.0, 1.0), 0.0)
    } else {
        (0.0, ((-a - rolling) / p.max_brake).clamp(0.0, 1.0))
    }
}

/// Pure-pursuit lookahead distance for a speed.
pub fn lookahead(speed: f64) -> f64 {
    (2.0 + 0.6 * speed).clamp(3.0, 12.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_brake_stops_within_the_expected_distance() {
        let p = VehicleParams::CAR;
        let mut s = VehicleState::at(Pose2::default(), 8.0);
        let mut t = 0.0;
        while s.speed > 0.0 && t < 10.0 {
            s.step(&p, &Control::STOP, 0.05);
            t += 0.05;
        }
        let expect = 8.0 * 8.0 / (2.0 * (p.max_brake + VehicleParams::ROLLING));
        assert!((s.pose.x - expect).abs() < 0.3, "{} vs {expect}", s.pose.x);
    }

    #[test]
    fn positive_steer_turns_right_as_in_carla() {
        let p = VehicleParams::CAR;
        let mut s = VehicleState::at(Pose2::default(), 5.0);
        for _ in 0..40 {
            s.step(&p, &Control { steer: 0.5, throttle: 0.3, brake: 0.0 }, 0.05);
        }
        assert!(s.pose.yaw < -0.3 && s.pose.y < 0.0, "{:?}", s.pose);
    }

    #[test]
    fn pedals_invert_the_acceleration_model() {
        let p = VehicleParams::CAR;
        let s = VehicleState::at(Pose2::default(), 6.0);
        for a in [-6.0, -1.0, 0.0, 1.0, 2.0] {
            let (th, br) = pedals_for(&s, &p, a);
            let got = s.acceleration(&p, &Control { steer: 0.0, throttle: th, brake: br });
            assert!((got - a).abs() < 1e-9, "{a} -> {got}");
        }
    }

    #[test]
    fn nan_controls_are_neutralised() {
        let c = Control { steer: f64::NAN, throttle: f64::INFINITY, brake: -3.0 }.sanitized();
        assert_eq!(c, Control { steer: 0.0, throttle: 0.0, brake: 0.0 });
    }

    #[test]
    fn pure_pursuit_tracks_a_circle() {
        let p = VehicleParams::CAR;
        let r = 12.0;
        let mut s = VehicleState::at(Pose2::new(0.0, -r, 0.0), 5.0);
        for _ in 0..400 {
            let pos = s.pose.pos();
            let ang = pos.y.atan2(pos.x) + lookahead(s.speed) / r;
            let target = Vec2::new(ang.cos(), ang.sin()) * r;
            let steer = pure_pursuit(&s, &p, target);
            let (th, br) = pedals_for(&s, &p, 0.5 * (5.0 - s.speed));
            s.step(&p, &Control { steer, throttle: th, brake: br }, 0.05);
        }
        assert!((s.pose.pos().norm() - r).abs() < 0.6, "radius {}", s.pose.pos().norm());
    }
}
