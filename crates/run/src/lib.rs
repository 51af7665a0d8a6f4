//! Runs of stalefusion: one TOML file ([`RunConfig`]) names the data (simulated sources are
//! simulated on first use), the sample assembly and augmentation, the model preset with
//! overrides, the trainer and the evaluation sets. [`task::DetectorTask`] is the detector's
//! training task for the `train` crate's trainer; [`evaluate`] measures a model on named
//! validation sets (the paper's table).

pub mod config;
pub mod curve;
mod error;
pub mod evaluate;
pub mod model;
pub mod policy;
pub mod sources;
pub mod task;

pub use config::{EvalSet, RunConfig, Stage};
pub use error::RunError;
pub use evaluate::{EvalOptions, SetResult, evaluate};
pub use policy::{Branch, Policy};
pub use task::DetectorTask;
