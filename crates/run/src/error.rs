//! Errors of a run.

/// What can go wrong setting up, training or evaluating a run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A config file or value is wrong (the message names the file and key).
    #[error("{0}")]
    Config(String),
    /// The data could not be simulated, found or assembled.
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
