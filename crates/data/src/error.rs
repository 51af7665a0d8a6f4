//! Errors of sample assembly. Every error names the log it concerns.

use std::path::PathBuf;

use stalefusion_geom::Nanos;

/// Anything that can go wrong opening a dataset or assembling a sample.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset has no samples; the message says why (no logs given, every log unreadable
    /// or without the needed topics, ...).
    #[error("empty dataset: {0}")]
    EmptyDataset(String),
    /// The sample config is invalid.
    #[error("invalid sample config: {0}")]
    Config(String),
    /// A sample index or key outside the dataset.
    #[error("sample {index} is out of range (the dataset has {len} samples)")]
    OutOfRange {
        /// The index asked for.
        index: usize,
        /// Number of samples.
        len: usize,
    },
    /// Reading the log failed (it could not be opened, or a message is damaged).
    #[error(transparent)]
    Log(#[from] stalefusion_logs::LogError),
    /// The log lacks something a sample needs.
    #[error("{}: {what}", log.display())]
    Missing {
        /// The log.
        log: PathBuf,
        /// What is missing.
        what: String,
    },
    /// A camera frame does not decode as the JPEG its calibration describes.
    #[error("{}: camera {camera} frame at T_C = {t_c} ns: {reason}", log.display())]
    Image {
        /// The log.
        log: PathBuf,
        /// Camera name.
        camera: String,
        /// Frame capture time.
        t_c: Nanos,
        /// Why.
        reason: String,
    },
    /// Samples that cannot be stacked into one batch (no samples, different image sizes or
    /// pillar grids, arrays whose lengths disagree with their shapes).
    #[error("cannot batch samples: {0}")]
    Batch(String),
}

/// Result with a [`DataError`].
pub type Result<T, E = DataError> = std::result::Result<T, E>;
