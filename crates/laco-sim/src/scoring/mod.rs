//! Scoring protocol: turns episode summaries into route completion (RC),
//! infraction score (IS) and driving score (DS), as pure functions.
//!
//! The default protocol is the paper's (LangCoop supplementary, "Metric
//! Description"), which follows the CARLA leaderboard; the two CARLA
//! leaderboard presets are available for comparison. The protocol object also
//! carries the termination thresholds, so the simulator reads them from here.
//!
//! - [`EpisodeSummary`]: what one episode produced (the simulator's output, the
//!   `laco score` input).
//! - [`ScoringProtocol::score`]: one summary to a [`RouteScore`].
//! - [`mean_scores`]: suite figures as means of per-route figures.
//! - [`parse_summaries`]: JSON text to validated summaries, with errors that name
//!   the file, the episode and the field.

mod error;
mod parse;
mod protocol;
mod summary;

#[cfg(test)]
mod tests;

pub use error::ScoreError;
pub use parse::parse_summaries;
pub use protocol::{
    MIN_SPEED_MAX_PENALTY, MeanScore, Penalties, RouteScore, ScoringPreset, ScoringProtocol,
    mean_scores,
};
pub use summary::{EpisodeSummary, InfractionKind, Infractions, Termination};
