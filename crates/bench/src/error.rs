//! Errors of a benchmark.

use std::path::PathBuf;

/// What can go wrong preparing or running a benchmark. Each variant keeps its source.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The benchmark segment could not be simulated.
    #[error("simulating the benchmark segment: {0}")]
    Sim(#[from] stalefusion_sim::segment::SimError),
    /// The benchmark samples could not be assembled or batched.
    #[error(transparent)]
    Data(#[from] stalefusion_data::DataError),
    /// The model could not be built or run.
    #[error(transparent)]
    Detector(#[from] stalefusion_detector::DetectorError),
    /// A YOLOX config has no channel plan.
    #[error(transparent)]
    Yolox(#[from] stalefusion_yolox::YoloxConfigError),
    /// The simulated segment gave fewer samples than asked for.
    #[error("the benchmark segment gave {got} samples, {want} were asked for")]
    TooFewSamples {
        /// Samples assembled.
        got: usize,
        /// Samples asked for.
        want: usize,
    },
    /// The default rig has no camera to take the image size from.
    #[error("the default rig has no camera")]
    NoCamera,
    /// A layer report could not be read.
    #[error("{}: {source}", path.display())]
    Read {
        /// The report.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A file is not a layer report.
    #[error("{}: not a layer report: {source}", path.display())]
    Report {
        /// The report.
        path: PathBuf,
        /// Why.
        source: serde_json::Error,
    },
    /// A file could not be written.
    #[error("writing {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A tensor's data could not be read back as the element type asked for.
    #[error("reading tensor data: {0:?}")]
    TensorData(burn::tensor::DataError),
    /// A report could not be serialized.
    #[error("serializing a report: {0}")]
    Json(#[from] serde_json::Error),
    /// The device could not be synchronized (a backend error).
    #[error("device sync failed: {0}")]
    Sync(String),
}

impl From<burn::tensor::DataError> for BenchError {
    fn from(e: burn::tensor::DataError) -> Self {
        BenchError::TensorData(e)
    }
}

impl BenchError {
    /// A failed write of `path`.
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        BenchError::Write {
            path: path.to_path_buf(),
            source,
        }
    }
}
