//! Geometry shared by every stage of stalefusion: time stamps, SE(3) poses and their
//! interpolation, the rolling-shutter pinhole camera, 3D and 2D boxes, object classes.
//!
//! This crate knows nothing of logs, tensors or files; every other crate may depend on it.
//!
//! Conventions (see `DESIGN.md`): `world` is fixed; `ego` is x forward, y left, z up; camera
//! frames follow OpenCV (x right, y down, z forward). Times in logs are `u64` nanoseconds;
//! time differences in features are `f32`/`f64` seconds.

pub mod boxes;
pub mod camera;
pub mod class;
pub mod detection;
pub mod pose;
pub mod range;
pub mod time;

pub use boxes::{Box2, Box3};
pub use camera::{CameraModel, ProjectError};
pub use class::Class;
pub use detection::Detection;
pub use pose::{Pose, PoseTrack, interpolate_pose, planar_pose};
pub use time::{Nanos, secs, secs_between, to_nanos};

/// Re-exported so every crate names the same nalgebra.
pub use nalgebra;
