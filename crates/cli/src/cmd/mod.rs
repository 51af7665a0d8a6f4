//! One module per subcommand.

pub mod profile;
pub mod show;
pub mod simulate;
