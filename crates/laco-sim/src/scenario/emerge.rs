//! A pedestrian (or cyclist) waits behind an occluder at the kerb and steps out
//! across the road when the vehicle comes close (LangCoop's "pedestrian crossing
//! from behind an occluding kiosk"; CARLA's DynamicObjectCrossing).

use serde::{Deserialize, Serialize};

use super::{DEFAULT_TIMEOUT_S, ScenarioInstance, ScenarioSpec, Side, Trigger, site};
use crate::actors::ActorClass;
use crate::actors::walker::WalkMode;
use crate::map::PropKind;
use super::Stage;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmergeSpec {
    /// Connected vehicle whose route places and triggers it.
    #[serde(default)]
    pub vehicle: usize,
    /// Where along that route the walker crosses, metres from its start.
    pub at_m: f64,
    #[serde(default)]
    pub side: Side,
    /// Distance of the vehicle to the crossing point that starts the walker; default from timing.
    #[serde(default)]
    pub trigger_m: Option<f64>,
    /// What hides the walker.
    #[serde(default = "default_occluder")]
    pub occluder: PropKind,
    /// Crossing speed; defaults 2.6 m/s (pedestrian, running) and 5.0 m/s (cyclist).
    #[serde(default)]
    pub speed_mps: Option<f64>,
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
}

fn default_occluder() -> PropKind {
    PropKind::Kiosk
}
fn default_timeout() -> f64 {
    DEFAULT_TIMEOUT_S
}

/// Speed the trigger distance is tuned for: a vehicle cruising near the limit.
const DESIGN_SPEED: f64 = 8.0;
/// Half a car length: the trigger aims at the car's front, not its centre.
const HALF_CAR: f64 = 2.3;

pub(crate) fn spawn(world: &mut dyn Stage, spec: &ScenarioSpec, s: &EmergeSpec, class: ActorClass) -> Result<ScenarioInstance, String> {
    let site = site(world, s.vehicle, s.at_m)?;
    let speed = s.speed_mps.unwrap_or(if class == ActorClass::Cyclist { 5.0 } else { 2.6 });
    if !(speed.is_finite() && speed > 0.2 && speed < 15.0) {
        return Err(format!("speed_mps = {speed} must be between 0.2 and 15"));
    }
    let (out, kerb, far_kerb) = match s.side {
        Side::Right => (site.right, site.kerb_right, site.kerb_left),
        Side::Left => (-site.right, site.kerb_left, site.kerb_right),
    };
    let fwd = crate::geom::dir(site.heading);
    let kerb_pt = site.pos + out * kerb;
    let size = s.occluder.default_size();
    // The occluder stands just upstream of the walker; a kiosk on the sidewalk at the kerb,
    // a truck or bus parked in the kerb lane (then the route must not use that lane there).
    // Where the walker waits: its front 0.45 m behind the kerb.
    let half_len = if class == ActorClass::Cyclist { 0.9 } else { 0.3 };
    let (occ_center, start) = match s.occluder {
        PropKind::Kiosk | PropKind::Hedge => (
            kerb_pt + out * (0.5 * size[1] + 0.2) - fwd * (0.5 * size[0] + 0.5),
            kerb_pt + out * (0.45 + half_len),
        ),
        PropKind::Truck | PropKind::Bus => {
            if kerb < world.map().lane_width * 1.2 {
                return Err("a parked truck needs the route to keep off the kerb lane here (use a kiosk)".into());
            }
            (kerb_pt - out * (0.5 * size[1] + 0.25) - fwd * (0.5 * size[0] + 0.8), kerb_pt - out * 0.6)
        }
    };
    let occ = world.add_static(Some(s.occluder), occ_center, site.heading, size);
    let target = site.pos - out * (far_kerb + 2.0);
    let to_heading = (target - start).y.atan2((target - start).x);
    let walker = world.add_walker(class, start, to_heading, speed, WalkMode::Idle);
    if let crate::actors::ActorRef::Walker(w) = walker
        && let Some(w) = world.walker_mut(w as usize)
    {
        w.threat = Some([site.pos.x, site.pos.y]);
    }
    world.keep_clear(site.pos, 25.0);

    // The walker should reach the vehicle's path when a vehicle cruising at the design speed
    // has its front 1 m short of it: too late for a vehicle that has not seen the walker,
    // in time for one that slowed down because it saw the walker waiting at the kerb.
    // Distance from the walker's front to the edge of a car driving on the route.
    let to_path = ((start - site.pos).dot(&out) - half_len - 1.0).max(0.0);
    let trigger_m = s.trigger_m.unwrap_or(HALF_CAR + 1.0 + DESIGN_SPEED * to_path / speed);
    if !(trigger_m.is_finite() && trigger_m > 0.0) {
        return Err(format!("trigger_m = {trigger_m} must be positive"));
    }
    let mut inst = ScenarioInstance::new(spec, s.vehicle, Trigger::Progress(s.at_m - trigger_m), s.at_m, s.timeout_s, vec![walker, occ]);
    inst.target = Some(target);
    Ok(inst)
}

pub fn fire(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    let (crate::actors::ActorRef::Walker(w), Some(to)) = (inst.actors[0], inst.target) else { return };
    let Some(walker) = world.walker_mut(w as usize) else { return };
    if walker.mode == WalkMode::Idle {
        walker.mode = WalkMode::Crossing { from: walker.pos, to, s: 0.0, resume: None };
    }
}
