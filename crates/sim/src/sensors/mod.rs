//! Sensor models: spinning LiDARs ([`lidar`]), rolling-shutter cameras ([`camera`]) and radars
//! ([`radar`]), each sensing a [`World`] at the exact instants its hardware would.
//!
//! Every model is a pure function of the world, its config, its mount pose, the capture time and
//! an RNG passed in, so the same seed gives the same bytes. The timeline (which sweep, frame or
//! scan happens when, the camera phase lock, latency) lives in the segment driver, not here.
//!
//! Frames: each sensor's *body* frame is x forward, y left, z up, placed on the ego by a
//! [`Mount`]. LiDAR and radar points are expressed in that body frame at their own capture
//! instant (no motion compensation). Cameras use the OpenCV frame (x right, y down, z forward),
//! [`Mount::camera_pose`].
//!
//! Entry points: [`simulate_sweep`], [`render_frame`] (or [`render_image`] + [`encode_jpeg`]),
//! [`simulate_scan`]; the `*_with_truth` variants also return which object produced each
//! point. [`default_rig`] is the paper-like rig, [`validate_rig`] checks a rig. [`demo`] is a
//! fixed street scene for benchmarks and quick looks, independent of the world generator.
//!
//! Shared pieces, one file each: `mount` ([`Mount`], the OpenCV camera frame), `rig` (the
//! default rig and its check), `check` (field validation), `random` (draws and stateless
//! hashes), `motion` (time offsets, sensor and object-point velocities), `snapshot` (azimuth
//! sector culling and the frozen object snapshot the ray casters query), `testutil`
//! (hand-made worlds for the tests).
//!
//! Speed (one core, release, demo street of ~200 objects; `cargo bench -p stalefusion-sim
//! --bench sensors`): a 32x1024 LiDAR sweep ~5 ms, a 384x192 camera frame ~5 ms to render plus
//! ~2 ms JPEG, a radar scan 0.1-0.4 ms; one simulated second of the default rig ~0.5 s.

pub mod camera;
pub mod demo;
pub mod lidar;
pub mod radar;
mod raster;

pub use camera::{
    CameraConfig, RenderedFrame, RenderedImage, encode_jpeg, render_frame, render_image,
};
pub use lidar::{LidarConfig, simulate_sweep, simulate_sweep_with_truth};
pub use radar::{RadarConfig, RadarOrigin, simulate_scan, simulate_scan_with_truth};

/// A sensor configuration that cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensorConfigError {
    /// A field has a value outside its valid range.
    #[error("sensor `{sensor}`: `{field}` {reason}")]
    Invalid {
        /// Sensor name.
        sensor: String,
        /// Field name as written in the config.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Two sensors of the same modality share a name (their topics would collide).
    #[error("duplicate {modality} name `{name}`")]
    DuplicateName {
        /// `lidar`, `camera` or `radar`.
        modality: &'static str,
        /// The repeated name.
        name: String,
    },
}

mod check;
mod motion;
mod mount;
mod random;
mod rig;
mod snapshot;
#[cfg(test)]
mod tests;
#[cfg(test)]
pub(crate) mod testutil;

pub(crate) use check::{Check, invalid};
pub(crate) use motion::{object_point_velocity, offset_time, sensor_velocity};
pub use mount::{Mount, body_from_opencv};
pub(crate) use random::{cell_noise, chance, gauss, hash64, poisson};
pub use rig::{default_rig, validate_rig};
pub(crate) use snapshot::{SectorIndex, Snapshot};
