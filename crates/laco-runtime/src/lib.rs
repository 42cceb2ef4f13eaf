//! laco-runtime: the three processes of a route, side by side.
//!
//! - [`orchestrator`] (`laco run`): creates the route's services (`laco_proto::ports`),
//!   writes the session, spawns the other two, enforces the V2V channel from payload headers
//!   alone (publishing delivery permits), injects process faults, watches for dead agents,
//!   and collects the scored results;
//! - [`simulator`] (`laco process simulator`, spawned by the orchestrator): steps the world
//!   in lock-step with the agents, publishing observations and the ground truth;
//! - [`agent`] (`laco process agent`, one per connected vehicle): fuses what its permit
//!   delivers, decides (a driver, or the model in a communication mode of `laco-agent`),
//!   publishes its payload and its control;
//! - [`bridge`] (`laco process bridge`, one per host when `laco run --hosts` splits a run
//!   across iceoryx2 domains): carries every sample a host's processes exchange with the
//!   others over Zenoh.
//!
//! Each is a sequence of named phases (setup, handshake, tick loop, shutdown). The tick
//! protocol they follow, step by step, is the module doc of `laco_proto::wire`; the
//! channels they open, `laco_proto::ports`.

pub mod agent;
pub mod bridge;
pub mod error;
pub mod orchestrator;
pub mod simulator;
