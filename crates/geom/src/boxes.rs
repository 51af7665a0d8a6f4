//! Oriented 3D boxes and axis-aligned 2D image boxes.

use crate::camera::{CameraModel, MIN_DEPTH};
use crate::pose::Pose;
use nalgebra::{Point3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// An oriented 3D box with a velocity, in some frame (world, ego or camera).
///
/// The box's own axes: x along its length (heading), y along its width, z along its height.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Box3 {
    /// Centre, metres.
    pub center: Point3<f64>,
    /// Length, width, height, metres.
    pub size: Vector3<f64>,
    /// Orientation of the box axes in the frame.
    pub rotation: UnitQuaternion<f64>,
    /// Velocity of the centre, m/s, in the frame.
    pub velocity: Vector3<f64>,
}

impl Box3 {
    /// A box standing upright in a z-up frame with heading `yaw` about +z.
    pub fn upright(
        center: Point3<f64>,
        size: Vector3<f64>,
        yaw: f64,
        velocity: Vector3<f64>,
    ) -> Self {
        Self {
            center,
            size,
            rotation: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            velocity,
        }
    }

    /// An upright box in an OpenCV camera frame (y down) with KITTI `rotation_y` about the
    /// camera y axis: the box's height axis points up (camera −y), its length along
    /// `(cos ry, 0, −sin ry)`. Inverse of [`Box3::rotation_y`].
    pub fn in_camera(
        center: Point3<f64>,
        size: Vector3<f64>,
        rotation_y: f64,
        velocity: Vector3<f64>,
    ) -> Self {
        let about_y = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), rotation_y);
        let height_up =
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
        Self {
            center,
            size,
            rotation: about_y * height_up,
            velocity,
        }
    }

    /// The box expressed in another frame: `pose` maps this box's frame into the new one.
    /// Velocities rotate with the frame (the frames are taken as not moving relative to each
    /// other; ego motion is handled by the caller).
    pub fn transformed(&self, pose: &Pose) -> Box3 {
        Box3 {
            center: pose * self.center,
            size: self.size,
            rotation: pose.rotation * self.rotation,
            velocity: pose.rotation * self.velocity,
        }
    }

    /// The box moved `dt` seconds along its velocity (the constant-velocity model).
    pub fn advanced(&self, dt: f64) -> Box3 {
        Box3 {
            center: self.center + self.velocity * dt,
            ..*self
        }
    }

    /// Heading about +z of a z-up frame (world, ego).
    pub fn yaw_z(&self) -> f64 {
        let d = self.rotation * Vector3::x();
        d.y.atan2(d.x)
    }

    /// KITTI `rotation_y` of a box in an OpenCV camera frame: rotation about the camera y axis,
    /// 0 when the box's length points along camera +x.
    pub fn rotation_y(&self) -> f64 {
        let d = self.rotation * Vector3::x();
        (-d.z).atan2(d.x)
    }

    /// The eight corners, in the box's frame. Order: bit 0 = +length, bit 1 = +width,
    /// bit 2 = +height (so corner `i` and `i ^ 1` share a length edge).
    pub fn corners(&self) -> [Point3<f64>; 8] {
        let h = self.size / 2.0;
        std::array::from_fn(|i| {
            let local = Vector3::new(
                if i & 1 != 0 { h.x } else { -h.x },
                if i & 2 != 0 { h.y } else { -h.y },
                if i & 4 != 0 { h.z } else { -h.z },
            );
            self.center + self.rotation * local
        })
    }

    /// The twelve edges as corner index pairs.
    pub const EDGES: [(usize, usize); 12] = [
        (0, 1),
        (2, 3),
        (4, 5),
        (6, 7),
        (0, 2),
        (1, 3),
        (4, 6),
        (5, 7),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ];

    /// Whether a point (same frame) lies inside the box, with `margin` metres of slack.
    pub fn contains(&self, p: &Point3<f64>, margin: f64) -> bool {
        let local = self.rotation.inverse() * (p - self.center);
        let h = self.size / 2.0;
        local.x.abs() <= h.x + margin
            && local.y.abs() <= h.y + margin
            && local.z.abs() <= h.z + margin
    }

    /// The 2D box of this (camera-frame) box in the image: the hull of its projected corners,
    /// with edges clipped at the near plane, clipped to the image. `None` when nothing of the
    /// box is in front of the camera or the hull misses the image.
    pub fn project_to_image(&self, camera: &CameraModel) -> Option<Box2> {
        let corners = self.corners();
        let mut hull: Option<Box2> = None;
        let mut add = |p: &Point3<f64>| {
            if let Ok((u, v)) = camera.project_unbounded(p) {
                let b = hull.get_or_insert(Box2::new(u, v, u, v));
                b.x1 = b.x1.min(u);
                b.y1 = b.y1.min(v);
                b.x2 = b.x2.max(u);
                b.y2 = b.y2.max(v);
            }
        };
        for c in &corners {
            if c.z >= MIN_DEPTH {
                add(c);
            }
        }
        // Where an edge crosses the near plane, its crossing point bounds the visible part.
        for (a, b) in Self::EDGES {
            let (pa, pb) = (corners[a], corners[b]);
            if (pa.z - MIN_DEPTH) * (pb.z - MIN_DEPTH) < 0.0 {
                let s = (MIN_DEPTH - pa.z) / (pb.z - pa.z);
                let mut p = pa + (pb - pa) * s;
                p.z = MIN_DEPTH;
                add(&p);
            }
        }
        hull?.clipped(camera.width as f64, camera.height as f64)
    }
}

/// An axis-aligned image box in pixels, `(x1, y1)` top-left and `(x2, y2)` bottom-right.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Box2 {
    /// Left edge, pixels.
    pub x1: f64,
    /// Top edge, pixels.
    pub y1: f64,
    /// Right edge, pixels.
    pub x2: f64,
    /// Bottom edge, pixels.
    pub y2: f64,
}

impl Box2 {
    /// A box from its corners.
    pub fn new(x1: f64, y1: f64, x2: f64, y2: f64) -> Self {
        Self { x1, y1, x2, y2 }
    }

    /// Width in pixels (0 when degenerate).
    pub fn width(&self) -> f64 {
        (self.x2 - self.x1).max(0.0)
    }

    /// Height in pixels (0 when degenerate).
    pub fn height(&self) -> f64 {
        (self.y2 - self.y1).max(0.0)
    }

    /// Area in square pixels.
    pub fn area(&self) -> f64 {
        self.width() * self.height()
    }

    /// The box clipped to `[0, w] x [0, h]`; `None` if nothing is left.
    pub fn clipped(&self, w: f64, h: f64) -> Option<Box2> {
        let b = Box2::new(
            self.x1.max(0.0),
            self.y1.max(0.0),
            self.x2.min(w),
            self.y2.min(h),
        );
        (b.x2 > b.x1 && b.y2 > b.y1).then_some(b)
    }

    /// Intersection over union with another box.
    pub fn iou(&self, other: &Box2) -> f64 {
        let iw = (self.x2.min(other.x2) - self.x1.max(other.x1)).max(0.0);
        let ih = (self.y2.min(other.y2) - self.y1.max(other.y1)).max(0.0);
        let inter = iw * ih;
        let union = self.area() + other.area() - inter;
        if union <= 0.0 { 0.0 } else { inter / union }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn corners_and_containment() {
        let b = Box3::upright(
            Point3::new(10.0, 0.0, 1.0),
            Vector3::new(4.0, 2.0, 2.0),
            FRAC_PI_2,
            Vector3::zeros(),
        );
        // Rotated 90°: length now runs along y.
        assert!(b.contains(&Point3::new(10.0, 1.9, 1.0), 0.0));
        assert!(!b.contains(&Point3::new(11.5, 0.0, 1.0), 0.0));
        let c = b.corners();
        assert!((c[0] - Point3::new(11.0, -2.0, 0.0)).norm() < 1e-12);
        assert!((b.yaw_z() - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn rotation_y_follows_kitti() {
        // A box whose length points along camera -z (away from the viewer... toward it) has
        // rotation_y = +pi/2 per KITTI's direction (cos ry, 0, -sin ry).
        let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2);
        let b = Box3 {
            center: Point3::new(0.0, 0.0, 10.0),
            size: Vector3::new(4.0, 2.0, 1.5),
            rotation: r,
            velocity: Vector3::zeros(),
        };
        assert!((b.rotation_y() - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn in_camera_round_trips_rotation_y_and_stands_upright() {
        for ry in [-3.0, -1.2, 0.0, 0.4, 2.9] {
            let b = Box3::in_camera(
                Point3::new(1.0, 1.5, 20.0),
                Vector3::new(4.0, 2.0, 1.5),
                ry,
                Vector3::zeros(),
            );
            assert!((b.rotation_y() - ry).abs() < 1e-12, "{ry}");
            let up = b.rotation * Vector3::z();
            assert!((up - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        }
    }

    #[test]
    fn projected_box_matches_hand_computation() {
        let cam = CameraModel::from_fov(400, 200, FRAC_PI_2, 0.0, 0.0); // fx = 200
        // Axis-aligned cube in camera frame, 2 m wide, centred 10 m ahead.
        let b = Box3 {
            center: Point3::new(0.0, 0.0, 10.0),
            size: Vector3::new(2.0, 2.0, 2.0),
            rotation: UnitQuaternion::identity(),
            velocity: Vector3::zeros(),
        };
        let b2 = b.project_to_image(&cam).unwrap();
        // Near face at z = 9: x = ±1 → u = 200 ± 200/9.
        assert!((b2.x1 - (200.0 - 200.0 / 9.0)).abs() < 1e-9);
        assert!((b2.x2 - (200.0 + 200.0 / 9.0)).abs() < 1e-9);
        assert!((b2.y1 - (100.0 - 200.0 / 9.0)).abs() < 1e-9);
        // Fully behind: nothing.
        let behind = Box3 {
            center: Point3::new(0.0, 0.0, -10.0),
            ..b
        };
        assert!(behind.project_to_image(&cam).is_none());
    }

    #[test]
    fn straddling_box_is_clipped_not_lost() {
        let cam = CameraModel::from_fov(400, 200, FRAC_PI_2, 0.0, 0.0);
        let b = Box3 {
            center: Point3::new(0.5, 0.0, 0.0),
            size: Vector3::new(2.0, 2.0, 4.0),
            rotation: UnitQuaternion::identity(),
            velocity: Vector3::zeros(),
        };
        let b2 = b.project_to_image(&cam).unwrap();
        assert!(b2.x2 <= 400.0 && b2.x1 >= 0.0 && b2.area() > 0.0);
    }

    #[test]
    fn iou_known_values() {
        let a = Box2::new(0.0, 0.0, 2.0, 2.0);
        let b = Box2::new(1.0, 0.0, 3.0, 2.0);
        assert!((a.iou(&b) - 2.0 / 6.0).abs() < 1e-12);
        assert_eq!(a.iou(&Box2::new(5.0, 5.0, 6.0, 6.0)), 0.0);
        assert!((a.iou(&a) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn advanced_moves_along_velocity() {
        let b = Box3::upright(
            Point3::origin(),
            Vector3::new(1.0, 1.0, 1.0),
            0.0,
            Vector3::new(2.0, -1.0, 0.0),
        );
        assert!((b.advanced(0.5).center - Point3::new(1.0, -0.5, 0.0)).norm() < 1e-12);
    }
}
