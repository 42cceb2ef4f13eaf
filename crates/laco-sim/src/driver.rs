//! What drives a connected vehicle: anything that turns an observation into a control
//! each tick. The experts ([`crate::expert`], their factory `expert::experts`) are
//! drivers; so is the trained driving model (in `laco-agent`, which knows the model).

use crate::actors::{Control, ObjectState};
use crate::map::Map;
use crate::observation::Observation;
use crate::route::Route;

/// What the driver is given each tick besides its observation.
pub struct DriverInput<'a> {
    pub obs: &'a Observation,
    pub map: &'a Map,
    pub route: &'a Route,
    /// Ground truth (privileged driver only).
    pub truth: Option<&'a [ObjectState]>,
    /// Objects delivered by other vehicles (perception sharing), in addition to its own detections.
    pub shared: &'a [ObjectState],
}

/// What a driver decided before its controller turned it into a control: the quantities
/// the experts plan and the driving model outputs.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Decision {
    /// Desired free speed, m/s.
    pub v_des: f64,
    /// Where the front must come to rest, metres ahead (`None`: nothing to stop for).
    pub stop_m: Option<f64>,
    /// Speed of what is followed, m/s.
    pub lead_mps: f64,
    /// Lateral shift of the pursuit point, left positive, m.
    pub shift_m: f64,
}

/// A driver of one connected vehicle, called once per tick.
pub trait Driver: Send {
    fn drive(&mut self, input: &DriverInput) -> Control;

    /// The decision behind the last control, if the driver can say.
    fn decision(&self) -> Option<Decision> {
        None
    }

    /// Why it chose what it did last (for logs and renders), if it can say.
    fn reason(&self) -> &str {
        ""
    }
}

/// Makes the driver of connected vehicle `i` of an episode.
pub type DriverFactory<'a> = dyn Fn(usize) -> Result<Box<dyn Driver>, crate::error::DriverError> + Sync + 'a;
