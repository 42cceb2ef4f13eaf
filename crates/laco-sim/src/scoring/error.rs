//! Typed errors of the scoring module.

use thiserror::Error;

/// Everything that can go wrong while reading, validating or configuring scoring.
///
/// Errors from [`parse_summaries`](super::parse_summaries) are wrapped in
/// [`ScoreError::At`], so their message starts with the source name and, for
/// arrays, the episode index (0-based, in array order).
#[derive(Clone, Debug, PartialEq, Error)]
pub enum ScoreError {
    /// A field of a summary is missing, of the wrong type, or out of range.
    /// `field` is a path such as `infractions.red_light` or `min_speed_ratios[2]`.
    #[error("field \"{field}\": {reason}")]
    Field { field: String, reason: String },

    /// A value has the wrong overall shape (e.g. an episode that is not an object).
    #[error("expected {expected}, got {got}")]
    Shape { expected: &'static str, got: String },

    /// The text is not JSON; line and column as reported by serde_json (1-based).
    #[error("{file}: invalid JSON at line {line}, column {column}: {reason}")]
    Json {
        file: String,
        line: usize,
        column: usize,
        reason: String,
    },

    /// An error located in a source file and, for arrays, at an episode index.
    #[error("{file}: {}{inner}", episode_prefix(*.episode))]
    At {
        file: String,
        episode: Option<usize>,
        inner: Box<ScoreError>,
    },

    /// A preset name that is not one of [`ScoringPreset::NAMES`](super::ScoringPreset::NAMES).
    #[error(
        "unknown scoring preset \"{name}\"; valid presets: paper, leaderboard-1.0, leaderboard-2.0"
    )]
    UnknownPreset { name: String },
}

impl ScoreError {
    /// Shorthand for a [`ScoreError::Field`].
    pub(crate) fn field(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ScoreError::Field {
            field: field.into(),
            reason: reason.into(),
        }
    }

    /// The innermost error, looking through [`ScoreError::At`] wrappers.
    pub fn innermost(&self) -> &ScoreError {
        match self {
            ScoreError::At { inner, .. } => inner.innermost(),
            other => other,
        }
    }
}

fn episode_prefix(episode: Option<usize>) -> String {
    match episode {
        Some(i) => format!("episode {i}: "),
        None => String::new(),
    }
}
