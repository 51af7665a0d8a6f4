//! Model-agnostic training machinery for stalefusion: the training loop ([`Trainer`] running a
//! [`TrainTask`]), AdamW with parameter groups and global-norm clipping ([`optim`]),
//! learning-rate schedules ([`schedule`]), bit-exact checkpoints and resume ([`checkpoint`]),
//! the per-step metrics log ([`metrics`]) and a progress bar ([`progress`]).
//!
//! Knows nothing of the detector: the `run` crate implements [`TrainTask`] for it (loss of a step's
//! batch, and how its parameters split into learning-rate groups). Depends on Burn and
//! `stalefusion-config` only.
//!
//! Run directory layout:
//!
//! ```text
//! <out>/metrics.jsonl                              one JSON object per logged step
//! <out>/checkpoints/step_<NNNNNNNN>/model.bpk      weights (burnpack, with ParamIds)
//!                                  /optim_<group>.bpk  AdamW state of each group (burnpack)
//!                                  /state.json     step, seed, config hash, loss history
//! ```

pub mod checkpoint;
mod error;
pub mod metrics;
pub mod optim;
pub mod progress;
pub mod schedule;
pub mod trainer;

pub use error::TrainError;
pub use optim::{GradGroup, GroupOptimizers, OptimConfig, split_by_path};
pub use schedule::{LrScheduleConfig, ScheduleKind};
pub use trainer::{
    StepInfo, StepLoss, TrainOutput, TrainSummary, TrainTask, Trainer, TrainerConfig,
};
