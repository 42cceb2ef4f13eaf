//! What every LACO crate needs the same way, in one place so that a seed, a hash or a
//! percentile means the same everywhere:
//!
//! - [`rng`]: SplitMix64, the small seeded generator (initialisation, sampling, seed streams);
//! - [`hash`]: FNV-1a, for stable ids of configurations and names;
//! - [`stats`]: percentiles by one rank rule (nearest rank), mean and standard deviation.

pub mod hash;
pub mod rng;
pub mod stats;
