//! laco-orch: what the orchestrator of a run decides — the V2V channel (range,
//! latency, bandwidth, loss, outages, corruption), process faults, and the run's
//! results.

pub mod channel;
pub mod profile;
