//! Errors of a run.

use std::path::PathBuf;

/// What can go wrong setting up, training or evaluating a run. Errors of the libraries
/// below keep their kind and source; the message names the file (and key) where there is one.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A config value is wrong: the file (or `--set` origin) and what is wrong with which key.
    #[error("{}: {reason}", path.display())]
    Invalid {
        /// The config file, or where the value came from.
        path: PathBuf,
        /// What is wrong, naming the key.
        reason: String,
    },
    /// A key of a merged config (a `base` chain) is wrong: the file that wrote it.
    #[error("invalid config {} ({role}): key `{key}`: {message}", path.display())]
    Key {
        /// The file that wrote the key.
        path: PathBuf,
        /// Its place in the chain (`over its base ...`, `a base of ...`).
        role: String,
        /// The dotted key.
        key: String,
        /// What is wrong with its value.
        message: String,
    },
    /// A config could not be written back to TOML to merge it (a base, `--set`, an override).
    #[error("{}: {source}", path.display())]
    Toml {
        /// The config, or where it came from.
        path: PathBuf,
        /// Why.
        source: toml::ser::Error,
    },
    /// A run's saved `run.toml` is not TOML.
    #[error("{}: {source}", path.display())]
    RunFile {
        /// The file.
        path: PathBuf,
        /// Why.
        source: toml::de::Error,
    },
    /// A device name this build cannot run on.
    #[error("{0}")]
    Device(String),
    /// A path is neither a model, a checkpoint nor a run directory.
    #[error("{}: {reason}", path.display())]
    NotAModel {
        /// The path.
        path: PathBuf,
        /// What it is not.
        reason: String,
    },
    /// An evaluation set name that does not parse.
    #[error("eval set: {0}")]
    EvalSet(String),
    /// A config file could not be read or parsed (the error names the file and key).
    #[error(transparent)]
    ConfigFile(#[from] stalefusion_config::ConfigError),
    /// A simulated source could not be simulated.
    #[error("simulating the data: {0}")]
    Sim(#[from] stalefusion_sim::dataset::DatasetError),
    /// A set of logs could not be opened as a dataset.
    #[error("{what}: {source}")]
    Dataset {
        /// Which logs (`validation logs`, `set camera-stale-100ms`, ...).
        what: String,
        /// Why.
        source: stalefusion_data::DataError,
    },
    /// A sample could not be assembled or batched.
    #[error(transparent)]
    Sample(#[from] stalefusion_data::DataError),
    /// A directory of logs could not be listed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The data sources hold no logs, or not the ones asked for.
    #[error("data: {0}")]
    Data(String),
    /// Training failed.
    #[error(transparent)]
    Train(#[from] stalefusion_train::TrainError),
    /// The model could not be built, loaded or run.
    #[error(transparent)]
    Detector(#[from] stalefusion_detector::DetectorError),
    /// Evaluation output failed.
    #[error(transparent)]
    Eval(#[from] stalefusion_eval::EvalError),
}
