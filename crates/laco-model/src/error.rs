//! Typed errors: every failure while reading a checkpoint names the file and the field or
//! tensor at fault, so a bad model folder is diagnosed from the message alone.

use std::path::PathBuf;

/// Everything that can go wrong in this crate.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read or written.
    /// (The I/O error is part of the message, not a `source`, so that error chains print it once.)
    #[error("{}: {error}", path.display())]
    Io { path: PathBuf, error: std::io::Error },
    /// `config.json` is not valid JSON, or a field has the wrong JSON type.
    #[error("{}: malformed JSON at `{field}`: {message}", path.display())]
    Json {
        path: PathBuf,
        /// Path of the offending field (`.` for the document itself).
        field: String,
        message: String,
    },
    /// A config field is missing or has a value this crate cannot use.
    #[error("{}: field `{field}`: {reason}", path.display())]
    Config {
        path: PathBuf,
        field: String,
        reason: String,
    },
    /// `model_type` names an architecture this crate does not implement.
    #[error("{}: unsupported model_type `{model_type}` (supported: llama, qwen2)", path.display())]
    UnsupportedArchitecture { path: PathBuf, model_type: String },
    /// The rotary-position scaling named in the config is not implemented.
    #[error(
        "{}: unsupported rotary scaling `{rope_type}` in `{field}` (supported: default, linear, llama3)",
        path.display()
    )]
    UnsupportedRope {
        path: PathBuf,
        field: String,
        rope_type: String,
    },
    /// The weights file is not a readable safetensors file (truncated, garbage header, ...).
    #[error("{}: not a valid safetensors file: {message}", path.display())]
    Safetensors { path: PathBuf, message: String },
    /// A tensor the architecture needs is absent from the weights.
    #[error("{}: missing tensor `{name}`", path.display())]
    MissingTensor { path: PathBuf, name: String },
    /// A tensor has a shape other than the config implies.
    #[error("{}: tensor `{name}` has shape {found:?}, expected {expected:?}", path.display())]
    ShapeMismatch {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A tensor is stored in a dtype this crate does not convert from.
    #[error("{}: tensor `{name}` has unsupported dtype {dtype} (supported: F32, F16, BF16, F64)", path.display())]
    UnsupportedDtype {
        path: PathBuf,
        name: String,
        dtype: String,
    },
    /// A caller passed inputs that do not fit the model (wrong width, token out of vocabulary, ...).
    #[error("invalid input: {0}")]
    Input(String),
    /// A KV cache or foreign KV does not fit the model or the operation.
    #[error("invalid KV cache: {0}")]
    Cache(String),
    /// A tensor operation failed inside candle.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Result alias for this crate.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
