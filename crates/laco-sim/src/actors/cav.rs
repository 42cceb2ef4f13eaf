//! A connected vehicle: driven from outside (an expert, an agent process), scored by its
//! criteria along its route.

use rapier2d::prelude::ColliderHandle;

use super::{ActorRef, Control, VehicleParams, VehicleState};
use crate::criteria::Criteria;
use crate::route::Route;
use crate::scoring::EpisodeSummary;

/// A connected vehicle driven from outside (expert, agent process).
#[derive(Clone, Debug)]
pub struct Cav {
    pub id: u32,
    pub state: VehicleState,
    pub params: VehicleParams,
    pub route: Route,
    pub control: Control,
    pub criteria: Criteria,
    pub collider: ColliderHandle,
    /// Route arc length of the start of the lane tracking window.
    pub(crate) waiting_since: Option<f64>,
}

impl Cav {
    pub fn active(&self) -> bool {
        !self.criteria.is_done()
    }
    pub fn actor(&self) -> ActorRef {
        ActorRef::Cav(self.id)
    }
    pub fn summary(&self) -> EpisodeSummary {
        self.criteria.summary(&self.route, self.state.pose.pos())
    }
    /// Route arc length reached.
    pub fn progress(&self) -> f64 {
        self.criteria.traversed
    }
}
