//! Converters from public driving datasets into stalefusion logs (docs/log-format.md), so that
//! everything downstream (`show`, `profile`, `dataset stats`, `train`, `eval`, `infer`) reads
//! real data the way it reads the simulator's.
//!
//! - [`nuscenes`]: one log per nuScenes scene, from a dataroot in the official v1.0 schema
//!   (JSON tables, `.pcd.bin` LiDAR sweeps, binary radar `.pcd`, JPEG images).
//!
//! Depends on `geom` (times, poses, boxes) and `logs` (the writer) only, like the simulator.

pub mod nuscenes;

pub use nuscenes::{ImportError, ImportOptions, SceneSummary, import_scene, import_scenes};
