//! Benchmarks of stalefusion, apart from the runs: [`model`] measures whole presets
//! (parameters, FLOPs, inference latency, the training step, the loader's rate) on simulated
//! samples, [`layers`] times single layers for a side-by-side comparison with a PyTorch twin
//! (`scripts/bench/torch_twin.py`). `stalefusion bench` prints both.

mod error;
pub mod layers;
pub mod model;

pub use error::BenchError;
