//! Errors of evaluation: invalid criteria and unreadable / unwritable result files.

use std::path::PathBuf;

/// An evaluation error. File errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A match criterion with a value that cannot work (non-positive radius, IoU outside
    /// `(0, 1]`, not finite).
    #[error("invalid match criterion: {0}")]
    Criterion(String),
    /// A result file could not be created, written, renamed or read.
    #[error("cannot access {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A JSON result file could not be written or parsed.
    #[error("invalid JSON in {path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// Why.
        source: serde_json::Error,
    },
    /// A CSV result file does not have the expected shape.
    #[error("invalid CSV {path}: line {line}: {message}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// The 1-based line (of the record's start).
        line: usize,
        /// What is wrong.
        message: String,
    },
}
