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

/// A driver of one connected vehicle, called once per tick.
pub trait Driver: Send {
    fn drive(&mut self, input: &DriverInput) -> Control;

    /// Why it chose what it did last (for logs and renders), if it can say.
    fn reason(&self) -> &str {
        ""
    }
}

/// Makes the driver of connected vehicle `i` of an episode.
pub type DriverFactory<'a> = dyn Fn(usize) -> Result<Box<dyn Driver>, crate::error::DriverError> + Sync + 'a;
