//! The errors of a training run. Every error that touches a file names it.

use std::path::PathBuf;

/// Why a training run (or one of its parts) failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file or directory could not be read, written, renamed or removed.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done (`"cannot write"`, `"cannot rename"` …).
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A JSON file (`state.json`, a `metrics.jsonl` line) could not be written or parsed.
    #[error("invalid JSON in {path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// Why.
        source: serde_json::Error,
    },
    /// A burnpack file (model or optimizer state) could not be written, read or applied.
    #[error("burnpack record {path}: {message}")]
    Record {
        /// The file.
        path: PathBuf,
        /// Burn's message.
        message: String,
    },
    /// A checkpoint is inconsistent with the run resuming from it.
    #[error("checkpoint {path}: {message}")]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What does not match.
        message: String,
    },
    /// A fresh (non-resuming) run was pointed at a directory that already holds checkpoints.
    #[error(
        "run directory {path} already holds checkpoints; resume it or choose another directory"
    )]
    RunExists {
        /// The run directory.
        path: PathBuf,
    },
    /// The loss became NaN / infinite or exploded; the run stopped before stepping the optimizer
    /// and wrote no checkpoint for this or any later step.
    #[error("training diverged at step {step}: loss {loss}")]
    Diverged {
        /// 0-based index of the step whose loss diverged (`step` of its metrics line is `step + 1`).
        step: u64,
        /// The offending loss value.
        loss: f64,
    },
    /// The loss was finite but the global gradient norm was not; the run stopped before
    /// stepping the optimizer, as for [`TrainError::Diverged`].
    #[error("training diverged at step {step}: gradient norm {norm}")]
    NonFiniteGradient {
        /// 0-based index of the step.
        step: u64,
        /// The gradient norm.
        norm: f64,
    },
    /// The trainer's configuration is unusable (checked before the first step).
    #[error("invalid training config: {0}")]
    Config(String),
    /// The task failed (building a batch, a loss term, …).
    #[error("training task: {0}")]
    Task(String),
}

impl TrainError {
    /// An I/O error naming `path`.
    pub fn io(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            action,
            path: path.into(),
            source,
        }
    }

    /// A burnpack record error naming `path`.
    pub fn record(path: impl Into<PathBuf>, error: impl std::fmt::Display) -> Self {
        Self::Record {
            path: path.into(),
            message: error.to_string(),
        }
    }

    /// A task-specific failure.
    pub fn task(message: impl Into<String>) -> Self {
        Self::Task(message.into())
    }
}
