//! A vehicle driving ahead on the route brakes as hard as it can, stands, and
//! drives on (LangCoop's "following a leading vehicle"). Placed ahead of the
//! leading connected vehicle it is hidden from the ones behind.

use serde::{Deserialize, Serialize};

use super::{DEFAULT_TIMEOUT_S, ScenarioInstance, ScenarioSpec, Trigger};
use crate::actors::ActorRef;
use crate::actors::traffic::Behavior;
use super::Stage;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeadBrakeSpec {
    /// The connected vehicle it drives ahead of.
    #[serde(default)]
    pub vehicle: usize,
    /// Initial distance ahead of that vehicle, along its route.
    #[serde(default = "gap")]
    pub gap_m: f64,
    #[serde(default = "speed")]
    pub speed_mps: f64,
    /// It brakes when the vehicle behind reaches this route arc length.
    pub at_m: f64,
    /// How long it stands before driving on.
    #[serde(default = "stand")]
    pub stand_s: f64,
    #[serde(default = "timeout")]
    pub timeout_s: f64,
}

fn gap() -> f64 {
    15.0
}
fn speed() -> f64 {
    7.0
}
fn stand() -> f64 {
    4.0
}
fn timeout() -> f64 {
    DEFAULT_TIMEOUT_S
}

pub(crate) fn spawn(world: &mut dyn Stage, spec: &ScenarioSpec, s: &LeadBrakeSpec) -> Result<ScenarioInstance, String> {
    let route = &world.cavs()[s.vehicle].route;
    if !(s.gap_m.is_finite() && s.gap_m >= 8.0) {
        return Err(format!("gap_m = {} must be at least 8", s.gap_m));
    }
    if !(s.speed_mps.is_finite() && s.speed_mps > 1.0 && s.speed_mps < 20.0) {
        return Err(format!("speed_mps = {} must be between 1 and 20", s.speed_mps));
    }
    if !(s.at_m.is_finite() && s.at_m > 0.0 && s.at_m < route.len()) {
        return Err(format!("at_m = {} is not on the route", s.at_m));
    }
    let piece = *route.piece_at(s.gap_m);
    if world.map().lanes[piece.lane].is_junction() {
        return Err("gap_m places the vehicle inside a junction".into());
    }
    let lane_s = piece.lane_s0 + (s.gap_m - piece.s0);
    let turn = route.junctions.first().map(|j| j.turn);
    let behavior = Behavior { speed: Some(s.speed_mps), turn, ..Behavior::BACKGROUND };
    let p = route.path.point_at(s.gap_m);
    world.keep_clear(p, 20.0);
    let v = world.add_vehicle(piece.lane, lane_s, s.speed_mps, s.speed_mps, behavior);
    Ok(ScenarioInstance::new(spec, s.vehicle, Trigger::Progress(s.at_m), s.at_m + s.gap_m + 10.0, s.timeout_s, vec![v]))
}

pub fn fire(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    let ScenarioSpec::LeadBrake(spec) = &inst.spec else { return };
    if let Some(&ActorRef::Vehicle(i)) = inst.actors.first() {
        let now = world.time();
        if let Some(v) = world.vehicle_mut(i as usize) {
            v.behavior.emergency_brake = true;
            inst.release_at = Some(now + v.state.speed / v.params.max_brake + spec.stand_s);
        }
    }
}

pub fn tick(inst: &mut ScenarioInstance, world: &mut dyn Stage) {
    let Some(at) = inst.release_at else { return };
    if world.time() < at {
        return;
    }
    inst.release_at = None;
    if let Some(&ActorRef::Vehicle(i)) = inst.actors.first() {
        if let Some(v) = world.vehicle_mut(i as usize) {
            v.behavior.emergency_brake = false;
        }
    }
}
