//! SE(3) poses, their interpolation, and a time-indexed pose track (the ego trajectory).

use crate::time::Nanos;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `parent <- child` (maps child-frame coordinates into the parent frame).
pub type Pose = Isometry3<f64>;

/// Interpolates between two poses: linear in translation, slerp in rotation.
/// `alpha = 0` gives `a`, `alpha = 1` gives `b`; values outside [0, 1] extrapolate.
pub fn interpolate_pose(a: &Pose, b: &Pose, alpha: f64) -> Pose {
    let t = a.translation.vector.lerp(&b.translation.vector, alpha);
    let r = if (0.0..=1.0).contains(&alpha) {
        a.rotation
            .try_slerp(&b.rotation, alpha, 1e-12)
            .unwrap_or(a.rotation)
    } else {
        // Extrapolate the relative rotation by scaling its axis-angle.
        let delta = a.rotation.inverse() * b.rotation;
        a.rotation * UnitQuaternion::from_scaled_axis(delta.scaled_axis() * alpha)
    };
    Isometry3::from_parts(Translation3::from(t), r)
}

/// A pose from a planar position and heading (yaw about +z), as the ego and agents move.
pub fn planar_pose(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// Poses sampled over time (e.g. `world <- ego` at 100 Hz), queried at any time by interpolation.
#[derive(Debug, Clone, Default)]
pub struct PoseTrack {
    times: Vec<Nanos>,
    poses: Vec<Pose>,
}

/// How far past the ends of a track [`PoseTrack::at`] extrapolates (one 100 Hz period).
pub const MAX_EXTRAPOLATION_NS: Nanos = 10_000_000;

impl PoseTrack {
    /// An empty track.
    pub fn new() -> Self {
        Self::default()
    }

    /// Builds a track from samples in any order; duplicate times keep the last sample.
    pub fn from_samples(mut samples: Vec<(Nanos, Pose)>) -> Self {
        samples.sort_by_key(|s| s.0);
        let mut track = Self::new();
        for (t, p) in samples {
            if track.times.last() == Some(&t) {
                if let Some(last) = track.poses.last_mut() {
                    *last = p;
                }
            } else {
                track.times.push(t);
                track.poses.push(p);
            }
        }
        track
    }

    /// Appends a sample; it must be later than the last one (else it is ignored and `false`
    /// returned).
    pub fn push(&mut self, t: Nanos, pose: Pose) -> bool {
        if self.times.last().is_some_and(|&last| t <= last) {
            return false;
        }
        self.times.push(t);
        self.poses.push(pose);
        true
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.times.len()
    }

    /// Whether the track has no samples.
    pub fn is_empty(&self) -> bool {
        self.times.is_empty()
    }

    /// The time span covered, if any.
    pub fn span(&self) -> Option<(Nanos, Nanos)> {
        Some((*self.times.first()?, *self.times.last()?))
    }

    /// The samples in time order.
    pub fn samples(&self) -> impl Iterator<Item = (Nanos, &Pose)> {
        self.times.iter().copied().zip(self.poses.iter())
    }

    /// The pose at `t`, interpolated between the neighbouring samples. Outside the track it
    /// extrapolates from the two end samples by at most [`MAX_EXTRAPOLATION_NS`]; further out
    /// it returns `None`.
    pub fn at(&self, t: Nanos) -> Option<Pose> {
        let n = self.times.len();
        match n {
            0 => None,
            1 => (self.times[0].abs_diff(t) <= MAX_EXTRAPOLATION_NS).then(|| self.poses[0]),
            _ => {
                let (first, last) = (self.times[0], self.times[n - 1]);
                if t + MAX_EXTRAPOLATION_NS < first || t > last + MAX_EXTRAPOLATION_NS {
                    return None;
                }
                // Index of the segment [i, i+1] to interpolate on (clamped at the ends).
                let i = match self.times.binary_search(&t) {
                    Ok(i) => return Some(self.poses[i]),
                    Err(i) => i.clamp(1, n - 1) - 1,
                };
                let (t0, t1) = (self.times[i], self.times[i + 1]);
                // Differences first: absolute epochs (~1.7e18 ns) lose resolution as f64.
                let alpha = crate::time::secs_between(t, t0) / crate::time::secs_between(t1, t0);
                Some(interpolate_pose(&self.poses[i], &self.poses[i + 1], alpha))
            }
        }
    }

    /// The motion-compensation transform of paper eq. 2, `H(t_to <- t_from) =
    /// pose(t_to)^-1 * pose(t_from)`: maps a point expressed in the child frame at `t_from` to
    /// the child frame at `t_to`.
    pub fn relative(&self, t_to: Nanos, t_from: Nanos) -> Option<Pose> {
        Some(self.at(t_to)?.inverse() * self.at(t_from)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn interpolation_is_linear_and_slerp() {
        let a = planar_pose(0.0, 0.0, 0.0, 0.0);
        let b = planar_pose(10.0, 2.0, 0.0, FRAC_PI_2);
        let m = interpolate_pose(&a, &b, 0.5);
        assert!((m.translation.vector - Vector3::new(5.0, 1.0, 0.0)).norm() < 1e-12);
        let yaw = m.rotation.euler_angles().2;
        assert!((yaw - FRAC_PI_2 / 2.0).abs() < 1e-12);
    }

    #[test]
    fn track_interpolates_and_bounds_extrapolation() {
        let track = PoseTrack::from_samples(vec![
            (10_000_000, planar_pose(1.0, 0.0, 0.0, 0.0)),
            (0, planar_pose(0.0, 0.0, 0.0, 0.0)),
        ]);
        let p = track.at(2_500_000).unwrap();
        assert!((p.translation.x - 0.25).abs() < 1e-12);
        // Extrapolation up to one period past the end.
        let p = track.at(15_000_000).unwrap();
        assert!((p.translation.x - 1.5).abs() < 1e-12);
        assert!(track.at(30_000_001).is_none());
    }

    #[test]
    fn interpolation_keeps_nanosecond_resolution_at_large_epochs() {
        let t0 = 1_700_000_000_000_000_000u64;
        let track = PoseTrack::from_samples(vec![
            (t0, planar_pose(0.0, 0.0, 0.0, 0.0)),
            (t0 + 10_000_000, planar_pose(0.1, 0.0, 0.0, 0.0)),
        ]);
        // 1 ns at 10 m/s is 1e-8 m.
        let p = track.at(t0 + 1).unwrap();
        assert!(
            (p.translation.x - 1e-8).abs() < 1e-12,
            "{}",
            p.translation.x
        );
    }

    #[test]
    fn relative_transform_compensates_ego_motion() {
        // Ego drives +x at 10 m/s. A static world point at x = 20 is seen at x = 20 - 10 t.
        let track = PoseTrack::from_samples(
            (0..=100)
                .map(|i| (i * 10_000_000, planar_pose(i as f64 * 0.1, 0.0, 0.0, 0.0)))
                .collect(),
        );
        let t_i = 200_000_000; // 0.2 s: point seen at x = 18
        let t_c = 500_000_000; // 0.5 s: should be at x = 15
        let h = track.relative(t_c, t_i).unwrap();
        let moved = h * Point3::new(18.0, 0.0, 0.0);
        assert!((moved.x - 15.0).abs() < 1e-9);
    }
}
