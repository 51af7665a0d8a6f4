//! Where a sensor sits on the vehicle, and the camera frame convention.

use super::*;
use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use stalefusion_geom::Pose;

/// Where a sensor sits on the vehicle: the `ego <- sensor body` transform as a translation and
/// roll/pitch/yaw (applied yaw, then pitch, then roll about the body axes, i.e.
/// `R = Rz(yaw) * Ry(pitch) * Rx(roll)`).
///
/// In a config file, fields left out of a sensor's `[mount]` table take the values of
/// `Mount::default()` (the roof LiDAR's spot: x 1.3, y 0, z 1.9, level), not those of that
/// sensor type's default mount; leaving out the whole table keeps the sensor's default mount.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mount {
    /// Position along ego x (forward from the rear axle), metres.
    pub x: f64,
    /// Position along ego y (left), metres.
    pub y: f64,
    /// Height above the ground, metres.
    pub z: f64,
    /// Roll about the body x axis, degrees.
    pub roll_deg: f64,
    /// Pitch about the body y axis, degrees (positive tilts the boresight down).
    pub pitch_deg: f64,
    /// Yaw about the body z axis, degrees (positive turns the boresight left).
    pub yaw_deg: f64,
}

impl Default for Mount {
    fn default() -> Self {
        Self {
            x: 1.3,
            y: 0.0,
            z: 1.9,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
        }
    }
}

impl Mount {
    /// A mount at `(x, y, z)` turned by `yaw_deg`, level.
    pub fn at(x: f64, y: f64, z: f64, yaw_deg: f64) -> Self {
        Self {
            x,
            y,
            z,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg,
        }
    }

    /// The `ego <- sensor body` pose (body: x forward, y left, z up).
    pub fn pose(&self) -> Pose {
        Isometry3::from_parts(
            Vector3::new(self.x, self.y, self.z).into(),
            UnitQuaternion::from_euler_angles(
                self.roll_deg.to_radians(),
                self.pitch_deg.to_radians(),
                self.yaw_deg.to_radians(),
            ),
        )
    }

    /// The `ego <- camera` pose with the camera frame in the OpenCV convention (x right, y down,
    /// z forward along the body's x axis).
    pub fn camera_pose(&self) -> Pose {
        self.pose() * Isometry3::from_parts(Vector3::zeros().into(), body_from_opencv())
    }

    pub(crate) fn validate(&self, sensor: &str) -> Result<(), SensorConfigError> {
        let all = [
            self.x,
            self.y,
            self.z,
            self.roll_deg,
            self.pitch_deg,
            self.yaw_deg,
        ];
        if all.iter().any(|v| !v.is_finite()) {
            return Err(invalid(sensor, "mount", "must have finite values"));
        }
        Ok(())
    }
}

/// The rotation `body <- opencv`: OpenCV x (right) is body -y, y (down) is body -z, z (forward)
/// is body +x.
pub fn body_from_opencv() -> UnitQuaternion<f64> {
    let m = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}
