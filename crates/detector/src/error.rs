//! Errors of building, loading and running the detector.

use std::path::PathBuf;

/// What can go wrong in this crate.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    /// A model config file could not be read or parsed.
    #[error(transparent)]
    Config(#[from] stalefusion_config::ConfigError),
    /// A preset name that is neither built in nor a file.
    #[error(
        "unknown model preset {name:?}: built-in presets are {known:?}, or give a path to a TOML file"
    )]
    UnknownPreset {
        /// The name given.
        name: String,
        /// The built-in names.
        known: Vec<String>,
    },
    /// A config whose parts do not fit.
    #[error("invalid model config: {0}")]
    Invalid(String),
    /// A checkpoint built for another model.
    #[error(
        "checkpoint {path} holds a {found:?} model but a {expected:?} model was asked for ({difference})"
    )]
    WrongModel {
        /// The checkpoint.
        path: PathBuf,
        /// The checkpoint's preset.
        found: String,
        /// The requested preset.
        expected: String,
        /// The first differing part of the configs.
        difference: String,
    },
    /// Reading or writing a checkpoint failed.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What happened.
        message: String,
    },
    /// A batch that does not fit the model.
    #[error("batch does not fit the model: {0}")]
    Batch(String),
}
