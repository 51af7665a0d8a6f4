//! Conversions between the plain message types of [`crate::types`] and the Foxglove protobuf
//! messages stored in a log. The writer and reader use these; they are public so that other
//! writers (e.g. inference outputs) build the same messages.
//!
//! Decoding is strict about the layout (`docs/log-format.md`): missing fields, wrong field types
//! and non-finite poses or label values are errors. Point values (including NaN) pass through.
//!
//! One module per message kind: `points` (LiDAR and radar point clouds), `camera` (frames and
//! calibrations), `transform` (`/tf` and the pose conversions), `labels` and `detections`
//! (scene updates and image annotations); all are re-exported here.

use foxglove::messages::Timestamp;
use stalefusion_geom::Nanos;

/// Why a message could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// A time does not fit Foxglove's `Timestamp` (u32 seconds).
    #[error("time {0} ns does not fit a Foxglove timestamp (seconds must fit in u32)")]
    TimeRange(Nanos),
    /// A sensor name that cannot be part of a topic.
    #[error("invalid sensor name {0:?} (use ASCII letters, digits, '_' or '-')")]
    Name(String),
    /// The payload is not a valid protobuf message of the expected schema.
    #[error("protobuf decode failed: {0}")]
    Protobuf(String),
    /// The message decodes but does not follow the layout.
    #[error("{0}")]
    Layout(String),
}

type Result<T> = std::result::Result<T, CodecError>;

pub(super) fn layout<T>(msg: impl Into<String>) -> Result<T> {
    Err(CodecError::Layout(msg.into()))
}

/// Schema names (`foxglove.X`) the layout uses, as stored in the MCAP schema records.
pub mod schema {
    /// `/lidar_*` and `/radar_*`.
    pub const POINT_CLOUD: &str = "foxglove.PointCloud";
    /// `/cam_*/image`.
    pub const COMPRESSED_IMAGE: &str = "foxglove.CompressedImage";
    /// `/cam_*/camera_info`.
    pub const CAMERA_CALIBRATION: &str = "foxglove.CameraCalibration";
    /// `/tf`.
    pub const FRAME_TRANSFORM: &str = "foxglove.FrameTransform";
    /// `/labels`.
    pub const SCENE_UPDATE: &str = "foxglove.SceneUpdate";
}

/// A log time as a Foxglove timestamp.
pub fn timestamp(t: Nanos) -> Result<Timestamp> {
    let sec = t / 1_000_000_000;
    let sec = u32::try_from(sec).map_err(|_| CodecError::TimeRange(t))?;
    Timestamp::new_checked(sec, (t % 1_000_000_000) as u32).ok_or(CodecError::TimeRange(t))
}

/// A Foxglove timestamp as nanoseconds (un-normalized nanoseconds are carried over).
pub fn nanos(ts: &Timestamp) -> Nanos {
    ts.total_nanos()
}

pub(super) fn required_time(ts: &Option<Timestamp>) -> Result<Nanos> {
    match ts {
        Some(ts) => Ok(nanos(ts)),
        None => layout("missing timestamp"),
    }
}

/// Checks a sensor name can be embedded in topics and frame ids.
pub fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(CodecError::Name(name.to_string()))
    }
}

mod camera;
mod detections;
mod labels;
mod points;
#[cfg(test)]
mod tests;
mod transform;

pub use camera::*;
pub use detections::*;
pub use labels::*;
pub use points::*;
pub use transform::*;
