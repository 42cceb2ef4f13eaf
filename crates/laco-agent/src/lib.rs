//! laco-agent: what drives a connected vehicle and what it says: features and descriptions
//! of an observation, the model driver, the communication modes (comm/, laco/), late fusion
//! of detections. The agent process that runs them is `laco_runtime::agent`.

pub mod comm;
pub mod drive;
pub mod features;
pub mod laco;
pub mod late_fusion;
pub mod text;
