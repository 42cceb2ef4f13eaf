//! The one error type of the bus: every variant names the run, the service or the path
//! that failed, so a log line says what to look at.

use std::fmt;
use std::path::PathBuf;

/// What the bus was doing when iceoryx2 refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IpcOp {
    CreateNode,
    ListNodes,
    CreateService,
    OpenService,
    OpenOrCreateService,
    CreatePublisher,
    CreateSubscriber,
    CreateNotifier,
    CreateListener,
    CreateWaitSet,
    AttachWaitSet,
    Wait,
    Loan,
    Send,
    Notify,
    Receive,
}

impl fmt::Display for IpcOp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            IpcOp::CreateNode => "creating node",
            IpcOp::ListNodes => "listing nodes",
            IpcOp::CreateService => "creating service",
            IpcOp::OpenService => "opening service",
            IpcOp::OpenOrCreateService => "opening or creating service",
            IpcOp::CreatePublisher => "creating a publisher on",
            IpcOp::CreateSubscriber => "creating a subscriber on",
            IpcOp::CreateNotifier => "creating a notifier on",
            IpcOp::CreateListener => "creating a listener on",
            IpcOp::CreateWaitSet => "creating a wait set for",
            IpcOp::AttachWaitSet => "attaching to a wait set",
            IpcOp::Wait => "waiting on",
            IpcOp::Loan => "loaning a sample from",
            IpcOp::Send => "sending on",
            IpcOp::Notify => "notifying",
            IpcOp::Receive => "receiving from",
        };
        f.write_str(s)
    }
}

/// Errors of the bus. iceoryx2's own error enums travel as the source.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("invalid run id {id:?}: {reason}")]
    InvalidRunId { id: String, reason: &'static str },
    #[error("invalid {kind} name {name:?} in run {run}: {reason}")]
    InvalidName { kind: &'static str, name: String, run: String, reason: String },
    #[error("run {run} is already in use by {alive} live iceoryx2 node(s)")]
    RunInUse { run: String, alive: usize },
    #[error("{op} {what:?} in run {run}")]
    Ipc {
        op: IpcOp,
        what: String,
        run: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("payload of {len} bytes exceeds the maximum of {max} bytes of channel {channel:?} in run {run}")]
    PayloadTooLarge { channel: String, run: String, len: usize, max: usize },
    #[error("channel {channel:?} in run {run} has no valid attribute {key:?} (was it created by laco-bus?)")]
    MissingAttribute { channel: String, run: String, key: &'static str },
    #[error("invalid capacity for channel {channel:?}: {reason}")]
    InvalidCapacity { channel: String, reason: String },
    /// A Zenoh session or port between hosts ([`crate::net`]).
    #[error("{what}: {reason}")]
    Net { what: String, reason: String },
    #[error("removing {path}")]
    Cleanup {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// `err` and its sources, `: `-separated (for log lines, which print no chain).
pub(crate) fn chain(err: &dyn std::error::Error) -> String {
    let mut s = err.to_string();
    let mut cur = err.source();
    while let Some(e) = cur {
        s += ": ";
        s += &e.to_string();
        cur = e.source();
    }
    s
}

impl BusError {
    pub(crate) fn ipc<E: std::error::Error + Send + Sync + 'static>(op: IpcOp, what: impl Into<String>, run: impl fmt::Display, source: E) -> Self {
        BusError::Ipc { op, what: what.into(), run: run.to_string(), source: Box::new(source) }
    }
}
