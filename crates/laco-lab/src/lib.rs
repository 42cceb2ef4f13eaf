//! laco-lab: what studies the runtime without being part of it.
//!
//! - [`dataset`]: training data, rollouts of the expert (and of the model, DAgger) with
//!   what the collaborators share; [`eval`]: how well the model describes a scene;
//!   [`analysis`]: the paper's attention study;
//! - [`bench`]: the benchmarks (`laco bench`): the agent's model and payload costs, the
//!   open-loop collaboration check, payload transport between processes, the world's speed;
//! - [`suite`]: the paper's experiments as sweeps of `laco run` over seeds (`laco bench
//!   suite`), with their tables and figures;
//! - [`render`]: top-down pictures of a world; [`plot`]: curves as PNG.

pub mod analysis;
pub mod bench;
pub mod dataset;
pub mod eval;
pub mod plot;
pub mod render;
pub mod suite;
