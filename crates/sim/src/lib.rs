//! The stalefusion sensor simulator: a procedural driving world and a sensor rig (spinning
//! LiDARs, rolling-shutter cameras, radars) with a latency model, writing one stalefusion log
//! (`.mcap`) per segment. Depends on `geom` and `logs` only.

pub mod config;
pub mod dataset;
pub mod latency;
pub mod scene;
pub mod segment;
pub mod sensors;
pub mod world;
