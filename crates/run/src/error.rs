//! Errors of a run.

use std::path::PathBuf;

/// What can go wrong setting up, training or evaluating a run. Errors of the libraries
/// below keep their kind and source; the message names the file (and key) where there is one.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A config value is wrong (the message names the file and key).
    #[error("{0}")]
    Config(String),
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
