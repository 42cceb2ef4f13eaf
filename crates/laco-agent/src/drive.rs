//! The model driver: features → VLA decision → controller → pedals and steering.
//!
//! The VLA decides a [`Motion`] (desired speed, where to stop and behind what, a lateral
//! shift); the controller turns it into a control the way the expert does: IDM on the
//! decided parts for the pedals, pure pursuit towards the route point one lookahead ahead
//! (shifted) for the steering. A decision that fails (it cannot for a valid model and
//! observation, but the error is not swallowed) brakes and is logged.

use std::sync::Arc;

use laco_model::vla::{Motion, Vla};
use laco_sim::actors::vehicle::{lookahead, pedals_for, pure_pursuit};
use laco_sim::actors::{ActorRef, Control, ObjectState, VehicleParams, VehicleState};
use laco_sim::driver::{Driver, DriverInput};
use laco_sim::geom::Vec2;
use laco_sim::observation::Observation;
use laco_sim::rules::Idm;
use laco_sim::sensors::RigSpec;

use crate::comm::CommAgent;
use crate::features;

/// Why a driving model could not be loaded: which model, and what is wrong with it.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", origin(.dir.as_deref()))]
pub struct LoadModelError {
    /// The model's folder (`None`: the built-in model).
    pub dir: Option<std::path::PathBuf>,
    pub source: Box<laco_model::ModelError>,
}

fn origin(dir: Option<&std::path::Path>) -> String {
    dir.map_or_else(|| "built-in model".to_string(), |d| format!("model {}", d.display()))
}

/// The driving model in `dir` (`None`: the one built into the binary), checked to fit this
/// build's feature layouts ([`check_model`]): what every process and tool that drives loads.
pub fn load_model(dir: Option<&std::path::Path>) -> Result<Vla, LoadModelError> {
    let vla = match dir {
        Some(d) => Vla::load(d),
        None => laco_model::vla::builtin(),
    };
    vla.and_then(|v| check_model(&v).map(|()| v)).map_err(|e| LoadModelError { dir: dir.map(std::path::Path::to_path_buf), source: Box::new(e) })
}

/// Checks that `vla` was trained on one of this crate's feature layouts, with its widths.
pub fn check_model(vla: &Vla) -> Result<(), laco_model::ModelError> {
    layout_fits(vla).map_err(laco_model::ModelError::Input)
}

fn layout_fits(vla: &Vla) -> Result<(), String> {
    let c = vla.config();
    let Some(layout) = features::Layout::named(&c.features) else {
        let known: Vec<&str> = features::Layout::ALL.iter().map(|l| l.name).collect();
        return Err(format!("the model was trained on features `{}`, this build computes {}", c.features, known.join(" or ")));
    };
    if c.obs_dim != layout.obs_dim() || c.state_dim != layout.state_dim() || c.route_dim != features::ROUTE_DIM {
        return Err(format!(
            "the model's features `{}` have {}/{}/{} floats (observation/state/route), this build's {}/{}/{}",
            c.features,
            c.obs_dim,
            c.state_dim,
            c.route_dim,
            layout.obs_dim(),
            layout.state_dim(),
            features::ROUTE_DIM
        ));
    }
    Ok(())
}

/// The pedals and steering for `motion` from `obs`.
pub fn control_for(obs: &Observation, motion: &Motion) -> Control {
    let p = VehicleParams::CAR;
    let idm = Idm::DEFAULT;
    let v = obs.speed;
    let v_des = motion.v_des.max(0.0) as f64;
    let mut acc = idm.free(v, v_des);
    if let Some(stop) = motion.stop_m {
        // Standstill (gap = s0) 0.1 m short of the stop point.
        acc = acc.min(idm.follow(v, v_des, stop as f64 + 0.4, motion.lead_mps.max(0.0) as f64, 0.5));
    }
    let state = VehicleState { pose: obs.pose, speed: v, steer: obs.steer };
    let target = pursuit_point(obs, lookahead(v), motion.shift_m as f64);
    let steer = pure_pursuit(&state, &p, obs.pose.to_world(target));
    let (throttle, brake) = pedals_for(&state, &p, acc);
    let brake = if v < 0.05 && acc < 0.0 { 1.0 } else { brake };
    Control { steer, throttle, brake }
}

/// The route point `ahead` metres on (ego frame), shifted `shift` metres to its left.
pub fn pursuit_point(obs: &Observation, ahead: f64, shift: f64) -> Vec2 {
    let wps: Vec<Vec2> = obs.waypoints.iter().map(|w| Vec2::new(w[0], w[1])).collect();
    let sp = laco_sim::observation::WAYPOINT_SPACING_M;
    if wps.is_empty() {
        return Vec2::new(ahead, shift);
    }
    // Waypoint k lies (k + 1) * spacing ahead; before the first, extrapolate back.
    let first_back = if wps.len() > 1 { wps[0] * 2.0 - wps[1] } else { Vec2::zeros() };
    let at = |k: isize| {
        if k < 0 { first_back } else { wps[(k as usize).min(wps.len() - 1)] }
    };
    let u = ahead / sp - 1.0;
    let k = u.floor() as isize;
    let f = u - k as f64;
    let (a, b) = (at(k), at(k + 1));
    let p = a + (b - a) * f;
    let t = b - a;
    let normal = if t.norm() > 1e-6 { Vec2::new(-t.y, t.x) / t.norm() } else { Vec2::new(0.0, 1.0) };
    p + normal * shift
}

/// A connected vehicle driven by the VLA without a model payload: ego only (the
/// `noncollab` path of [`CommAgent`]: the ego prefix, then the `<act>` step), or with the
/// collaborators' detections of late fusion (`--comm perception --driver model`) merged
/// into its own object tokens ([`crate::late_fusion::merge`]).
pub struct ModelDriver {
    agent: CommAgent,
    /// The last decision (for logs and renders).
    pub last: Motion,
    reason: String,
}

impl ModelDriver {
    pub fn new(vla: Arc<Vla>, rig: RigSpec) -> Self {
        Self { agent: CommAgent::ego_only(vla, rig), last: Motion::default(), reason: String::new() }
    }

    /// One decision from an observation (its own sensor frame only).
    pub fn decide(&mut self, obs: &Observation) -> Result<Motion, laco_model::ModelError> {
        let mut tick = self.agent.prefill(obs)?;
        self.agent.decide(&mut tick, &[])
    }

    /// One decision from an observation and the detections collaborators shared this tick
    /// (late fusion): the object tokens list the merged objects; the patches stay the
    /// ego's own rays.
    pub fn decide_with_shared(&mut self, obs: &Observation, shared: &[ObjectState]) -> Result<Motion, laco_model::ModelError> {
        if shared.is_empty() {
            return self.decide(obs);
        }
        let mut fused = obs.clone();
        fused.sensor.detections = crate::late_fusion::merge(&obs.sensor.detections, shared, ActorRef::Cav(obs.vehicle), obs.pose.pos());
        self.decide(&fused)
    }
}

/// The reason string of a decision, as the expert's are shown.
pub fn reason_of(m: &Motion) -> String {
    match m.stop_m {
        Some(d) => format!("stop in {d:.1} m"),
        None => format!("free at {:.1} m/s", m.v_des),
    }
}

impl Driver for ModelDriver {
    fn drive(&mut self, input: &DriverInput) -> Control {
        match self.decide_with_shared(input.obs, input.shared) {
            Ok(m) => {
                self.last = m;
                self.reason = reason_of(&m);
                control_for(input.obs, &m)
            }
            Err(e) => {
                tracing::error!(vehicle = input.obs.vehicle, "driving model failed, braking: {e}");
                self.reason = "model error".into();
                Control::STOP
            }
        }
    }

    fn reason(&self) -> &str {
        &self.reason
    }

    fn decision(&self) -> Option<laco_sim::driver::Decision> {
        Some(decision_of(&self.last))
    }
}

/// A model's motion as the decision a recording shows.
pub fn decision_of(m: &Motion) -> laco_sim::driver::Decision {
    laco_sim::driver::Decision { v_des: f64::from(m.v_des), stop_m: m.stop_m.map(f64::from), lead_mps: f64::from(m.lead_mps), shift_m: f64::from(m.shift_m) }
}

/// A driver factory for `laco_sim`'s episodes: the VLA for every vehicle.
pub fn model_drivers(vla: Arc<Vla>, rig: RigSpec) -> impl Fn(usize) -> Result<Box<dyn Driver>, laco_sim::error::DriverError> + Sync {
    move |_| Ok(Box::new(ModelDriver::new(vla.clone(), rig.clone())) as Box<dyn Driver>)
}

#[cfg(test)]
mod tests {
    use super::*;
    use laco_sim::geom::Pose2;

    #[test]
    fn pursuit_point_follows_the_waypoints() {
        let mut o = crate::features::tests_support::observation(Pose2::new(0.0, 0.0, 0.0));
        let p = pursuit_point(&o, 6.0, 0.0);
        assert!((p.x - 6.0).abs() < 1e-9 && p.y.abs() < 1e-9);
        let p = pursuit_point(&o, 3.0, 1.0);
        assert!((p.x - 3.0).abs() < 1e-9 && (p.y - 1.0).abs() < 1e-9, "before the first waypoint, shifted left");
        o.waypoints = (1..=10).map(|k| [0.0, 4.0 * k as f64]).collect();
        let p = pursuit_point(&o, 8.0, 1.0);
        assert!((p.x + 1.0).abs() < 1e-9 && (p.y - 8.0).abs() < 1e-9, "left of a route heading +y is -x");
    }

    #[test]
    fn the_controller_stops_where_told() {
        let mut o = crate::features::tests_support::observation(Pose2::new(0.0, 0.0, 0.0));
        o.speed = 8.0;
        let free = control_for(&o, &Motion { v_des: 8.0, ..Motion::default() });
        assert!(free.brake == 0.0);
        let stop = control_for(&o, &Motion { v_des: 8.0, stop_m: Some(8.0), ..Motion::default() });
        assert!(stop.brake > 0.5 && stop.throttle == 0.0, "{stop:?}");
        o.speed = 0.0;
        let hold = control_for(&o, &Motion { v_des: 8.0, stop_m: Some(0.0), ..Motion::default() });
        assert_eq!(hold.brake, 1.0);
    }
}
