//! The benchmarks of `laco bench`.
//!
//! - [`agent`]: `laco bench model` and `laco bench comm`, the driving model's step times and
//!   each communication mode's cost per decision;
//! - [`collab`]: `laco bench collab`, an open-loop check of collaboration;
//! - [`transport`]: `laco bench throughput`, payload delivery between two processes;
//! - [`sim`]: `laco bench sim`, the world's ticks per second.

pub mod agent;
pub mod collab;
pub mod sim;
pub mod transport;
