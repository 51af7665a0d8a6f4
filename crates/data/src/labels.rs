//! Training targets: ground-truth boxes moved to the camera time `T_C` with a constant-velocity
//! model, expressed in the camera frame, projected to 2D boxes, and marked ignore by the
//! documented rule ([`crate::IgnoreRule`], crate docs "Ignore rule").

use nalgebra::{Matrix3, Vector3};
use stalefusion_geom::{Box2, Box3, CameraModel, Class, Nanos, secs_between};
use stalefusion_logs::types::{Label, LabelSet};

use crate::config::IgnoreRule;
use crate::points::{CameraAtTc, PointSet};

/// One ground-truth object of a sample, at `T_C` in the camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Class (its index is the class id).
    pub class: Class,
    /// Track id of the object in its log.
    pub track_id: u64,
    /// The projected 3D box's hull clipped to the image, pixels.
    pub box2: Box2,
    /// The 3D box in the camera frame at `T_C`; `velocity` is the object's world-frame
    /// velocity (over ground) expressed in camera axes, m/s.
    pub box3: Box3,
    /// KITTI `rotation_y` of `box3`, radians.
    pub rotation_y: f64,
    /// LiDAR points of the sample inside the box (see the ignore rule).
    pub lidar_points: usize,
    /// Radar points of the sample inside the box.
    pub radar_points: usize,
    /// Fraction of the unclipped 2D box area inside the image.
    pub visible_fraction: f64,
    /// Neither a positive nor a negative for the loss.
    pub ignore: bool,
}

impl Target {
    /// The class index (0 = Car, 1 = Cyc, 2 = Ped).
    pub fn class_index(&self) -> usize {
        self.class.index()
    }

    /// `[x1, y1, x2, y2]`, pixels.
    pub fn box2_array(&self) -> [f32; 4] {
        let b = &self.box2;
        [b.x1 as f32, b.y1 as f32, b.x2 as f32, b.y2 as f32]
    }

    /// `[x, y, z, l, w, h, rotation_y, vx, vy, vz]` in the camera frame (m, rad, m/s).
    pub fn box3_array(&self) -> [f32; 10] {
        let b = &self.box3;
        [
            b.center.x as f32,
            b.center.y as f32,
            b.center.z as f32,
            b.size.x as f32,
            b.size.y as f32,
            b.size.z as f32,
            self.rotation_y as f32,
            b.velocity.x as f32,
            b.velocity.y as f32,
            b.velocity.z as f32,
        ]
    }
}

/// The projected hull of a camera-frame box without clipping to the image, pixels.
fn unclipped_hull(b: &Box3, model: &CameraModel) -> Option<Box2> {
    // `project_to_image` clips to [0, W] x [0, H]; on a virtual image with a margin of PAD
    // pixels on every side (same focal lengths, shifted principal point) the clip is a no-op
    // for any hull within PAD of the real image, which is shifted back afterwards.
    const PAD: f64 = 1e6;
    let big = CameraModel {
        width: model.width.saturating_add(2_000_000),
        height: model.height.saturating_add(2_000_000),
        cx: model.cx + PAD,
        cy: model.cy + PAD,
        ..*model
    };
    let h = b.project_to_image(&big)?;
    Some(Box2::new(h.x1 - PAD, h.y1 - PAD, h.x2 - PAD, h.y2 - PAD))
}

/// A box prepared for point counting: points at `T_i` are tested against the box where the
/// object was at `T_i`, `center - v dt`.
struct Counter {
    center: Vector3<f64>,
    velocity: Vector3<f64>,
    /// `T_ref - T_frame`, seconds: a point's `dt` is against the image's time, the box is at
    /// the reference time.
    dt_offset: f64,
    local_from_frame: Matrix3<f64>,
    half: Vector3<f64>,
    radius2: f64,
}

impl Counter {
    fn new(b: &Box3, margin: f64, dt_offset: f64) -> Self {
        let half = b.size / 2.0 + Vector3::repeat(margin);
        Self {
            center: b.center.coords,
            velocity: b.velocity,
            dt_offset,
            local_from_frame: *b.rotation.inverse().to_rotation_matrix().matrix(),
            half,
            radius2: half.norm_squared(),
        }
    }

    fn count(&self, set: &PointSet) -> usize {
        let f = set.num_features();
        let mut n = 0;
        for (i, q) in set.features.chunks_exact(f.max(1)).enumerate() {
            // Where the object was when the point was captured: `T_ref - T_i` before.
            let dt = set.dt.get(i).copied().unwrap_or(0.0) as f64 + self.dt_offset;
            let c = self.center - self.velocity * dt;
            let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - c;
            if d.norm_squared() > self.radius2 {
                continue;
            }
            let l = self.local_from_frame * d;
            if l.x.abs() <= self.half.x && l.y.abs() <= self.half.y && l.z.abs() <= self.half.z {
                n += 1;
            }
        }
        n
    }
}

/// The point sets whose returns inside a box decide whether it is findable; a missing set
/// counts zero points.
#[derive(Debug, Clone, Copy, Default)]
pub struct Evidence<'a> {
    /// The sample's LiDAR points.
    pub lidar: Option<&'a PointSet>,
    /// The sample's radar points.
    pub radar: Option<&'a PointSet>,
}

/// The targets of a sample: every labelled object moved from the label time to `T_C`
/// (constant velocity, world frame), into the camera frame, with its clipped 2D box; objects
/// whose box misses the image are dropped, the others are marked ignore by `rule`, counting
/// the evidence in `points` (LiDAR and radar of the sample).
pub fn targets_at(
    labels: &LabelSet,
    cam: &CameraAtTc,
    rule: &IgnoreRule,
    points: Evidence<'_>,
) -> Vec<Target> {
    let dt = secs_between(cam.t_c, labels.t);
    let mut out = Vec::new();
    for l in &labels.objects {
        let box3 = l.box3.advanced(dt).transformed(&cam.camera_from_world);
        let Some(box2) = box3.project_to_image(&cam.model) else {
            continue;
        };
        let full = unclipped_hull(&box3, &cam.model).map_or(0.0, |h| h.area());
        let visible_fraction = if full > 0.0 {
            (box2.area() / full).min(1.0)
        } else {
            0.0
        };
        let counter = Counter::new(&box3, rule.box_margin_m, secs_between(cam.t_c, cam.t_frame));
        let lidar_points = points.lidar.map_or(0, |s| counter.count(s));
        let radar_points = points.radar.map_or(0, |s| counter.count(s));
        let ignore = box2.width() < rule.min_box_px
            || box2.height() < rule.min_box_px
            || lidar_points < rule.min_lidar_points
            || radar_points < rule.min_radar_points
            || visible_fraction < rule.min_visible_fraction;
        out.push(Target {
            class: l.class,
            track_id: l.track_id,
            box2,
            rotation_y: box3.rotation_y(),
            box3,
            lidar_points,
            radar_points,
            visible_fraction,
            ignore,
        });
    }
    out
}

/// The label set at `t` between the sets `a` (before `t`) and `b` (after): an object in both
/// (by track id) is interpolated linearly in position, size and velocity and by slerp in
/// orientation, and takes the nearer set's class; an object in one set only is kept, moved by
/// its velocity, where `t` is nearer to that set than to the other (it appears or disappears
/// halfway).
pub fn interpolate_labels(a: &LabelSet, b: &LabelSet, t: Nanos) -> LabelSet {
    let span = secs_between(b.t, a.t);
    let w = if span > 0.0 {
        (secs_between(t, a.t) / span).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let moved = |l: &Label, from: Nanos| Label {
        box3: l.box3.advanced(secs_between(t, from)),
        ..l.clone()
    };
    let mut objects = Vec::new();
    for la in &a.objects {
        match b.objects.iter().find(|lb| lb.track_id == la.track_id) {
            Some(lb) => {
                let (p, q) = (&la.box3, &lb.box3);
                let nearer = if w < 0.5 { p.rotation } else { q.rotation };
                let rotation = if w == 0.0 || w == 1.0 {
                    nearer
                } else {
                    p.rotation.try_slerp(&q.rotation, w, 1e-9).unwrap_or(nearer)
                };
                objects.push(Label {
                    track_id: la.track_id,
                    class: if w < 0.5 { la.class } else { lb.class },
                    box3: Box3 {
                        center: p.center + (q.center - p.center) * w,
                        size: p.size.lerp(&q.size, w),
                        rotation,
                        velocity: p.velocity.lerp(&q.velocity, w),
                    },
                });
            }
            None if w < 0.5 => objects.push(moved(la, a.t)),
            None => {}
        }
    }
    if w >= 0.5 {
        for lb in &b.objects {
            if !a.objects.iter().any(|la| la.track_id == lb.track_id) {
                objects.push(moved(lb, b.t));
            }
        }
    }
    LabelSet { t, objects }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, UnitQuaternion};

    fn label(track_id: u64, x: f64, yaw: f64, vx: f64) -> Label {
        Label {
            track_id,
            class: Class::Car,
            box3: Box3::upright(
                Point3::new(x, 0.0, 0.0),
                Vector3::new(4.0, 2.0, 1.5),
                yaw,
                Vector3::new(vx, 0.0, 0.0),
            ),
        }
    }

    #[test]
    fn interpolated_labels_lie_between_the_keyframes() {
        let s = 1_000_000_000;
        let a = LabelSet {
            t: 10 * s,
            objects: vec![label(1, 0.0, 0.0, 2.0), label(2, 5.0, 0.0, 1.0)],
        };
        let b = LabelSet {
            t: 10 * s + s / 2,
            objects: vec![label(1, 1.0, 0.4, 2.0), label(3, -5.0, 0.0, -1.0)],
        };
        // A fifth of the way: track 1 interpolated, track 2 (only in a, the nearer) moved by
        // its velocity, track 3 (only in b) not yet there.
        let at = interpolate_labels(&a, &b, 10 * s + s / 10);
        assert_eq!(at.t, 10 * s + s / 10);
        let ids: Vec<u64> = at.objects.iter().map(|l| l.track_id).collect();
        assert_eq!(ids, [1, 2]);
        let one = &at.objects[0].box3;
        assert!((one.center.x - 0.2).abs() < 1e-12, "{}", one.center.x);
        assert!((one.rotation.euler_angles().2 - 0.08).abs() < 1e-9);
        assert!((one.velocity.x - 2.0).abs() < 1e-12);
        assert!((at.objects[1].box3.center.x - 5.1).abs() < 1e-12);
        // At the keyframes themselves the sets come back unchanged (track 2 or 3 aside).
        let at_a = interpolate_labels(&a, &b, a.t);
        assert_eq!(at_a.objects, a.objects);
        let at_b = interpolate_labels(&a, &b, b.t);
        let ids: Vec<u64> = at_b.objects.iter().map(|l| l.track_id).collect();
        assert_eq!(ids, [1, 3]);
        assert!((at_b.objects[0].box3.center.x - 1.0).abs() < 1e-12);
        assert!((at_b.objects[0].box3.rotation.euler_angles().2 - 0.4).abs() < 1e-9);
    }

    /// One 2 m car 10 m ahead of an identity camera, with `n_lidar` LiDAR and `n_radar` radar
    /// returns inside its box (and one far outside, which must not count).
    fn car_with_points(n_lidar: usize, n_radar: usize, rule: &IgnoreRule) -> Target {
        let model = CameraModel::from_fov(200, 100, std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let cam = CameraAtTc {
            t_c: 0,
            t_frame: 0,
            model,
            camera_from_world: stalefusion_geom::Pose::identity(),
        };
        let labels = LabelSet {
            t: 0,
            objects: vec![stalefusion_logs::types::Label {
                track_id: 7,
                class: Class::Car,
                box3: Box3 {
                    center: Point3::new(0.0, 0.0, 10.0),
                    size: Vector3::new(2.0, 2.0, 2.0),
                    rotation: UnitQuaternion::identity(),
                    velocity: Vector3::zeros(),
                },
            }],
        };
        let set = |n: usize, names: &'static [&'static str]| {
            let f = names.len();
            let mut features = Vec::new();
            for i in 0..=n {
                let mut row = vec![0.0f32; f];
                // The last point lies 20 m behind the box.
                row[0] = 0.1 * i as f32;
                row[2] = if i == n { 30.0 } else { 10.0 };
                features.extend(row);
            }
            PointSet {
                feature_names: names,
                features,
                uv: vec![[0.0, 0.0]; n + 1],
                dt: vec![0.0; n + 1],
            }
        };
        let lidar = set(n_lidar, &crate::LIDAR_FEATURES);
        let radar = set(n_radar, &crate::RADAR_FEATURES);
        let ev = Evidence {
            lidar: Some(&lidar),
            radar: Some(&radar),
        };
        let mut t = targets_at(&labels, &cam, rule, ev);
        assert_eq!(t.len(), 1);
        t.remove(0)
    }

    #[test]
    fn findable_needs_three_lidar_points_by_default() {
        let rule = IgnoreRule::default();
        let two = car_with_points(2, 0, &rule);
        assert_eq!((two.lidar_points, two.radar_points), (2, 0));
        assert!(two.ignore);
        // Radar returns alone do not make an object findable by default.
        assert!(car_with_points(2, 5, &rule).ignore);
        let three = car_with_points(3, 0, &rule);
        assert_eq!(three.lidar_points, 3);
        assert!(!three.ignore);
        // Both thresholds are configurable.
        let strict = IgnoreRule {
            min_lidar_points: 0,
            min_radar_points: 2,
            ..rule
        };
        assert!(car_with_points(0, 1, &strict).ignore);
        assert!(!car_with_points(0, 2, &strict).ignore);
    }

    #[test]
    fn unclipped_hull_extends_past_the_image() {
        let model = CameraModel::from_fov(100, 50, std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let b = Box3 {
            center: Point3::new(10.0, 0.0, 10.0),
            size: Vector3::new(2.0, 2.0, 2.0),
            rotation: UnitQuaternion::identity(),
            velocity: Vector3::zeros(),
        };
        let clipped = b.project_to_image(&model).unwrap();
        let full = unclipped_hull(&b, &model).unwrap();
        assert!(full.x2 > 100.0 && (clipped.x2 - 100.0).abs() < 1e-9);
        assert!((full.x1 - clipped.x1).abs() < 1e-6);
        assert!((full.y1 - clipped.y1).abs() < 1e-6);
    }
}
