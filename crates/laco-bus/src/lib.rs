//! The LACO runtime's message bus on iceoryx2 `ipc` services.
//!
//! - [`isolation`]: run isolation. A [`Run`] has its own iceoryx2 prefix, derived from a [`RunId`]
//!   that children get on their command line; [`Run::cleanup`] and [`RunGuard`] remove
//!   every file the run left in `/dev/shm` and `/tmp/iceoryx2`.
//! - [`net`]: Zenoh sessions between hosts, where a run is split across iceoryx2 domains.
//! - [`shm`]: zero-copy shared-memory `[u8]` slice channels with a `#[repr(C)]` header
//!   ([`SliceChannel`]), event wake-ups ([`Wakeup`]) and wait sets ([`Waiter`]).
//!
//! A header type for a channel:
//!
//! ```
//! use laco_bus::ZeroCopySend;
//!
//! #[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
//! #[repr(C)]
//! #[type_name("laco::ExampleHeader/1")]
//! struct ExampleHeader {
//!     tick: u64,
//!     sender: u32,
//!     flags: u32,
//! }
//! ```

pub mod error;
pub mod isolation;
pub mod net;
pub mod shm;

pub use shm::{
    Attachment, SliceChannel, SliceChannelConfig, SliceHeader, SliceLoan, SlicePublisher, SliceSample, SliceSubscriber, WaitOutcome,
    Waiter, Wakeable, Wakeup, WakeupListener, WakeupNotifier,
};
pub use error::{BusError, IpcOp};
pub use isolation::{CleanupReport, Run, RunGuard, RunId, RunNode, monotonic_ns};

/// The derive macro and trait for channel headers (the derive expects the trait in scope).
pub use iceoryx2::prelude::ZeroCopySend;
