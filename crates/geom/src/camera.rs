//! The rolling-shutter pinhole camera.
//!
//! Pixel coordinates put the origin at the top-left corner of the top-left pixel (the Foxglove
//! and OpenCV-with-half-pixel convention): pixel `(col, row)` covers `[col, col+1) x [row, row+1)`
//! and its centre is at `(col + 0.5, row + 0.5)`.
//!
//! Timing (paper §2.1): the frame time `T_C` is when the first row stops exposing; row `r`
//! stops exposing at `T_C + r * t_row`. The scene a row shows is the scene at the middle of its
//! exposure, `T_C + r * t_row - exposure / 2` ([`CameraModel::row_sample_offset_s`]).

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Why a point does not project into the image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProjectError {
    /// The point is behind (or too close to) the image plane.
    Behind,
    /// The point projects outside the image bounds.
    Outside,
}

/// Closest depth (m) a point may have and still be projected.
pub const MIN_DEPTH: f64 = 0.05;

/// Intrinsics and timing of one rolling-shutter camera (no distortion: the simulator renders
/// ideal pinhole images, and a converter for real data should undistort first).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Rolling-shutter row time `t_row`, seconds (25 µs in the paper).
    pub row_time_s: f64,
    /// Exposure time, seconds (5-15 ms in the paper).
    pub exposure_s: f64,
}

impl CameraModel {
    /// A camera with square pixels, the principal point at the centre and the given horizontal
    /// field of view (radians).
    pub fn from_fov(width: u32, height: u32, hfov: f64, row_time_s: f64, exposure_s: f64) -> Self {
        let fx = width as f64 / 2.0 / (hfov / 2.0).tan();
        Self {
            width,
            height,
            fx,
            fy: fx,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            row_time_s,
            exposure_s,
        }
    }

    /// The same camera with its image resampled to `width x height` pixels: focal lengths and
    /// principal point scaled per axis (pixel edges at integer coordinates, so `[0, W]` maps
    /// onto `[0, width]`), the row readout time scaled to the new row count.
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = f64::from(width) / f64::from(self.width.max(1));
        let sy = f64::from(height) / f64::from(self.height.max(1));
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            row_time_s: self.row_time_s / sy,
            exposure_s: self.exposure_s,
        }
    }

    /// Horizontal field of view, radians.
    pub fn hfov(&self) -> f64 {
        2.0 * (self.width as f64 / 2.0 / self.fx).atan()
    }

    /// The 3x3 intrinsic matrix, row-major (as `CameraCalibration.K`).
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// Projects a camera-frame point to pixel coordinates, without a bounds check.
    pub fn project_unbounded(&self, p: &Point3<f64>) -> Result<(f64, f64), ProjectError> {
        if p.z < MIN_DEPTH {
            return Err(ProjectError::Behind);
        }
        Ok((self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// Projects a camera-frame point to pixel coordinates inside the image.
    pub fn project(&self, p: &Point3<f64>) -> Result<(f64, f64), ProjectError> {
        let (u, v) = self.project_unbounded(p)?;
        if self.contains(u, v) {
            Ok((u, v))
        } else {
            Err(ProjectError::Outside)
        }
    }

    /// Whether pixel coordinates lie inside the image.
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64
    }

    /// The unit ray direction (camera frame) through pixel coordinates `(u, v)`.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0).normalize()
    }

    /// Seconds after `T_C` at which image row `row` stops exposing.
    pub fn row_end_offset_s(&self, row: u32) -> f64 {
        row as f64 * self.row_time_s
    }

    /// Seconds after `T_C` of the instant the scene in row `row` is sampled (mid-exposure).
    pub fn row_sample_offset_s(&self, row: u32) -> f64 {
        self.row_end_offset_s(row) - self.exposure_s / 2.0
    }

    /// The image row containing pixel coordinate `v` (clamped to the image).
    pub fn row_of(&self, v: f64) -> u32 {
        (v.max(0.0) as u32).min(self.height.saturating_sub(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resized_camera_projects_to_the_scaled_pixel() {
        let c = CameraModel {
            width: 1600,
            height: 900,
            fx: 1266.4,
            fy: 1266.4,
            cx: 816.3,
            cy: 491.5,
            row_time_s: 30e-6,
            exposure_s: 0.002,
        };
        let r = c.resized(384, 224);
        let p = Point3::new(1.5, -0.7, 12.0);
        let (u, v) = c.project_unbounded(&p).unwrap();
        let (ru, rv) = r.project_unbounded(&p).unwrap();
        assert!((ru - u * 384.0 / 1600.0).abs() < 1e-9 && (rv - v * 224.0 / 900.0).abs() < 1e-9);
        // The last row still ends reading out at the same instant.
        let last = |m: &CameraModel| m.row_end_offset_s(m.height);
        assert!((last(&r) - last(&c)).abs() < 1e-12);
    }

    fn cam() -> CameraModel {
        CameraModel::from_fov(384, 192, 70f64.to_radians(), 25e-6, 0.01)
    }

    #[test]
    fn projects_optical_axis_to_principal_point() {
        let c = cam();
        let (u, v) = c.project(&Point3::new(0.0, 0.0, 10.0)).unwrap();
        assert_eq!((u, v), (192.0, 96.0));
        assert!((c.hfov() - 70f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn ray_and_projection_are_inverse() {
        let c = cam();
        for &(u, v) in &[(0.5, 0.5), (100.25, 37.75), (383.9, 191.9)] {
            let p = Point3::from(c.ray(u, v) * 17.0);
            let (u2, v2) = c.project(&p).unwrap();
            assert!((u - u2).abs() < 1e-9 && (v - v2).abs() < 1e-9);
        }
    }

    #[test]
    fn rejects_behind_and_outside() {
        let c = cam();
        assert_eq!(
            c.project(&Point3::new(0.0, 0.0, -1.0)),
            Err(ProjectError::Behind)
        );
        assert_eq!(
            c.project(&Point3::new(100.0, 0.0, 1.0)),
            Err(ProjectError::Outside)
        );
    }

    #[test]
    fn rolling_shutter_row_times() {
        let c = cam();
        assert_eq!(c.row_end_offset_s(0), 0.0);
        assert!((c.row_end_offset_s(100) - 2.5e-3).abs() < 1e-15);
        assert!((c.row_sample_offset_s(0) + 5e-3).abs() < 1e-15);
    }
}
