//! The LACO runtime's protocol: what its processes (orchestrator, simulator, one agent per
//! vehicle) say to each other, as typed values every one of them shares.
//!
//! - [`session`]: the [`Session`] the orchestrator writes for a route and every child reads
//!   (map, route, episode, communication mode and options, limits, where results go).
//! - [`mode`]: the communication modes ([`CommMode`]) and [`options`]: their options
//!   ([`CommOptions`]: LACO's knobs and ablation switches).
//! - [`wire`]: the messages of the tick protocol, the services that carry them, and the
//!   limits of their fixed-size headers.
//! - [`ports`]: the catalogue of a route's channels: how each is sized, who creates,
//!   publishes and subscribes, and each process's ends of them.
//! - [`payload`]: the versioned header of every V2V payload ([`PayloadHeader`]) and its checks.
//! - [`bridge`]: the frames that carry those samples between hosts when a run is split
//!   across iceoryx2 domains (`laco run --hosts`).
//! - [`record`]: what `laco run --record` writes per route (the session, every tick, every
//!   V2V message's fate) and reads back.
//!
//! The transport (iceoryx2 services, run isolation) is `laco-bus`; what goes over it is here.

pub mod bridge;
pub mod mode;
pub mod options;
pub mod payload;
pub mod ports;
pub mod record;
pub mod session;
pub mod wire;

pub use mode::CommMode;
pub use options::{CommOptions, Depth, WireDType};
pub use payload::{DType, PayloadError, PayloadHeader};
pub use session::Session;

/// What is wrong with a value of the protocol: an option, a name, a session file.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ProtoError {
    /// A value (an option, a name) that is not valid; the message says which and why.
    #[error("{0}")]
    Invalid(String),
    /// A file (a session, a map) that cannot be read, written or understood.
    #[error("{}: {message}", path.display())]
    File { path: std::path::PathBuf, message: String },
}
