//! Test helpers, shared with the other model crates.

pub use stalefusion_testkit::*;
