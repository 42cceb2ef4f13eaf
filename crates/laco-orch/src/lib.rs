//! laco-orch: the orchestrator of a multi-process run — the V2V channel (range, latency,
//! bandwidth, loss, outages, corruption), process faults, the simulator process, and the
//! run's results.

pub mod channel;
pub mod error;
pub mod profile;
pub mod results;
pub mod run;
pub mod sim_server;
