//! What stops a route's processes (orchestrator, simulator, agent).

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Configuration or input that cannot work; named before any process starts where possible.
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Bus(#[from] laco_bus::BusError),
    /// A session, or a value of the protocol, that cannot be used.
    #[error(transparent)]
    Protocol(#[from] laco_proto::ProtoError),
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    /// The route's recording (`--record`) cannot be written.
    #[error("--record: {0}")]
    Recording(#[from] laco_sim::error::FileError),
    #[error("interrupted")]
    Interrupted,
    #[error("the simulator process failed: {0}")]
    Simulator(String),
}
