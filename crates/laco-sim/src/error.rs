//! Errors of this crate's edges that are not about configuration ([`crate::config`]) or one
//! subsystem (maps, suites, worlds, episodes, scores each have their own).

use std::path::PathBuf;

/// A file this crate writes or reads back (recordings, frames) that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("{}{}: {message}", path.display(), line.map(|l| format!(": line {l}")).unwrap_or_default())]
pub struct FileError {
    pub path: PathBuf,
    /// The line of a line-oriented file, from 1.
    pub line: Option<usize>,
    pub message: String,
}

impl FileError {
    pub fn new(path: &std::path::Path, message: impl Into<String>) -> FileError {
        FileError { path: path.to_path_buf(), line: None, message: message.into() }
    }
}

/// A driver that cannot be made for a vehicle (a [`crate::driver::DriverFactory`]'s error).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DriverError(pub String);
