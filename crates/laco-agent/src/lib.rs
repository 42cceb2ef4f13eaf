//! laco-agent: the vehicle agent process. It receives its observation and the delivered
//! V2V payloads, fuses what arrived, decides, and publishes its control and its own payload.

pub mod analysis;
pub mod bench;
pub mod collab_bench;
pub mod comm;
pub mod dataset;
pub mod drive;
pub mod eval;
pub mod features;
pub mod laco;
pub mod late_fusion;
pub mod process;
pub mod text;
