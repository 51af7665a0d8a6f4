//! One module per subcommand.

pub mod dataset;
pub mod profile;
pub mod show;
pub mod simulate;
