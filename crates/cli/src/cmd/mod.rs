//! One module per subcommand.

pub mod bench;
pub mod bench_layers;
pub mod calibrate;
pub mod dataset;
pub mod eval;
pub mod export;
pub mod import;
pub mod infer;
pub mod plot;
pub mod profile;
pub mod report;
pub mod show;
pub mod simulate;
pub mod train;
