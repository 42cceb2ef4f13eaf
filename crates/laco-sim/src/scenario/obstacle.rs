//! A broken-down vehicle with its hazard lights on blocks the route's lane;
//! vehicles must pass it in the neighbouring lane (LangCoop's "following a
//! leading vehicle with obstacle / lane change").

use serde::{Deserialize, Serialize};

use super::{DEFAULT_TIMEOUT_S, ScenarioInstance, ScenarioSpec, Trigger, site};
use crate::actors::traffic::Behavior;
use super::Stage;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleSpec {
    #[serde(default)]
    pub vehicle: usize,
    /// Where along the route the obstacle stands.
    pub at_m: f64,
    #[serde(default = "timeout")]
    pub timeout_s: f64,
}

fn timeout() -> f64 {
    DEFAULT_TIMEOUT_S
}

pub(crate) fn spawn(world: &mut dyn Stage, spec: &ScenarioSpec, s: &ObstacleSpec) -> Result<ScenarioInstance, String> {
    let site = site(world, s.vehicle, s.at_m)?;
    let route = &world.cavs()[s.vehicle].route;
    if route.piece_at(s.at_m - 15.0).lane != route.piece_at(s.at_m + 15.0).lane {
        return Err("the route changes lanes within 15 m of at_m; place the obstacle where it keeps its lane".into());
    }
    let lane = &world.map().lanes[site.lane];
    if lane.left.is_none() && lane.right.is_none() {
        return Err("the route's lane there has no neighbouring lane to pass in".into());
    }
    let lane_s = lane.path.project(site.pos).s;
    let behavior = Behavior { parked: true, hold: true, ..Behavior::BACKGROUND };
    world.keep_clear(site.pos, 20.0);
    let v = world.add_vehicle(site.lane, lane_s, 0.0, 0.0, behavior);
    Ok(ScenarioInstance::new(spec, s.vehicle, Trigger::Progress(s.at_m - 40.0), s.at_m, s.timeout_s, vec![v]))
}
