//! Motion compensation and projection of LiDAR and radar points into one camera image.
//!
//! A point captured at `T_i` in a sensor frame goes to the ego frame (static extrinsic
//! `ego <- sensor`), then to the ego frame at the camera time `T_C` by paper eq. 2,
//! `H(T_C <- T_i) = pose(T_C)^-1 pose(T_i)` with the ego poses interpolated from the log, then
//! to the camera frame (`camera <- ego`), is projected by the pinhole model and kept only when
//! it lands inside the image. Ego motion only is compensated: a moving object's points stay
//! where the object was at `T_i`.

use nalgebra::{Matrix3, Point3, Vector3};
use stalefusion_geom::camera::MIN_DEPTH;
use stalefusion_geom::{CameraModel, Nanos, Pose, PoseTrack, secs_between};
use stalefusion_logs::types::{LidarSweep, RadarPoint};

/// Points of one modality that project into the image, with their features.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointSet {
    /// Feature names, in column order (see [`crate::LIDAR_FEATURES`] and
    /// [`crate::RADAR_FEATURES`]).
    pub feature_names: &'static [&'static str],
    /// Row-major `[len, feature_names.len()]` features.
    pub features: Vec<f32>,
    /// Pixel coordinates `(u, v)` of every point (origin at the top-left image corner).
    pub uv: Vec<[f32; 2]>,
    /// `dt = T_C - T_i` of every point, seconds (kept even when the `dt` feature is off).
    pub dt: Vec<f32>,
}

impl PointSet {
    /// An empty set with these feature columns.
    pub fn empty(feature_names: &'static [&'static str]) -> Self {
        Self {
            feature_names,
            features: Vec::new(),
            uv: Vec::new(),
            dt: Vec::new(),
        }
    }

    /// Number of features per point.
    pub fn num_features(&self) -> usize {
        self.feature_names.len()
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.uv.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.uv.is_empty()
    }

    /// The features of point `i`.
    pub fn point(&self, i: usize) -> &[f32] {
        let f = self.num_features();
        &self.features[i * f..(i + 1) * f]
    }

    /// The column of feature `name`, if present.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.feature_names.iter().position(|n| *n == name)
    }
}

/// What happened to the input points of one modality.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PointStats {
    /// Points read from the log.
    pub input: usize,
    /// Dropped: a non-finite coordinate, time or attribute.
    pub non_finite: usize,
    /// Dropped: `T_i` (or `T_C`) outside the ego pose track.
    pub no_pose: usize,
    /// Dropped: behind the camera.
    pub behind: usize,
    /// Dropped: projects outside the image.
    pub outside: usize,
    /// Kept.
    pub kept: usize,
}

impl PointStats {
    /// Adds another count.
    pub fn add(&mut self, o: &PointStats) {
        self.input += o.input;
        self.non_finite += o.non_finite;
        self.no_pose += o.no_pose;
        self.behind += o.behind;
        self.outside += o.outside;
        self.kept += o.kept;
    }
}

/// The camera at its capture time `T_C`: the transform of any sensor's points captured at
/// `T_i` into this camera frame.
#[derive(Debug, Clone, Copy)]
pub struct CameraAtTc {
    /// Camera time `T_C` the geometry is at (pose, motion compensation, labels), ns.
    pub t_c: Nanos,
    /// Capture time of the image the points are paired with, ns: `dt` is measured against it
    /// (paper eq. 1's `T_C`). Equal to `t_c` unless that image is older or newer than the
    /// geometry (a stale frame under the `on-time` reference convention).
    pub t_frame: Nanos,
    /// Intrinsics.
    pub model: CameraModel,
    /// `camera <- world` at `T_C`.
    pub camera_from_world: Pose,
}

impl CameraAtTc {
    /// The camera with extrinsic `ego <- camera` at `t_c`; `None` when `t_c` is outside the
    /// ego pose track.
    pub fn new(
        track: &PoseTrack,
        ego_from_camera: &Pose,
        model: CameraModel,
        t_c: Nanos,
    ) -> Option<Self> {
        let world_from_ego = track.at(t_c)?;
        Some(Self {
            t_c,
            t_frame: t_c,
            model,
            camera_from_world: (world_from_ego * ego_from_camera).inverse(),
        })
    }

    /// The same geometry paired with the image captured at `t_frame`: only `dt` changes.
    pub fn with_frame_time(self, t_frame: Nanos) -> Self {
        Self { t_frame, ..self }
    }

    /// `camera(T_C) <- sensor(T_i)` = `camera <- ego` · `H(T_C <- T_i)` · `ego <- sensor`
    /// (paper eq. 2), or `None` when `t_i` is outside the pose track.
    pub fn camera_from_sensor(
        &self,
        track: &PoseTrack,
        ego_from_sensor: &Pose,
        t_i: Nanos,
    ) -> Option<Pose> {
        Some(self.camera_from_world * track.at(t_i)? * ego_from_sensor)
    }

    /// `dt = T_C - T_i` against the image's capture time, seconds.
    pub fn dt(&self, t_i: Nanos) -> f64 {
        secs_between(self.t_frame, t_i)
    }
}

/// A sensor-frame point on its way into the image.
pub(crate) struct RawPoint<const K: usize> {
    pub xyz: [f32; 3],
    /// The message time the point's offset is relative to (`T_L`, `T_R`), ns.
    pub base: Nanos,
    /// The point's time offset from `base`, seconds: `T_i = base + t`.
    pub t: f32,
    /// The point's attributes (intensity; or rcs, snr, doppler, interval).
    pub attrs: [f32; K],
}

/// A point moved into the camera frame, before projection.
pub(crate) struct CameraPoint<const K: usize> {
    pub p: Vector3<f64>,
    pub t_i: Nanos,
    pub attrs: [f32; K],
}

/// The transform for a run of points sharing a capture time (a LiDAR column, a radar scan):
/// computed once per distinct `(base, t)`.
struct Memo {
    base: Nanos,
    t_bits: u32,
    /// `T_i` and `camera(T_C) <- sensor(T_i)` as rotation + translation; `None` when the time
    /// is unusable (before the epoch, outside the pose track).
    h: Option<(Nanos, Matrix3<f64>, Vector3<f64>)>,
}

/// Stage 1: the sensor-frame points moved into the camera frame at `T_C`. Non-finite points,
/// points outside the pose track and points behind the camera are counted and dropped.
pub(crate) fn to_camera<const K: usize>(
    cam: &CameraAtTc,
    track: &PoseTrack,
    ego_from_sensor: &Pose,
    input: impl Iterator<Item = RawPoint<K>>,
    out: &mut Vec<CameraPoint<K>>,
    stats: &mut PointStats,
) {
    let mut memo: Option<Memo> = None;
    for p in input {
        stats.input += 1;
        let finite = p.t.is_finite()
            && p.xyz.iter().all(|v| v.is_finite())
            && p.attrs.iter().all(|v| v.is_finite());
        if !finite {
            stats.non_finite += 1;
            continue;
        }
        let t_bits = p.t.to_bits();
        if memo
            .as_ref()
            .is_none_or(|m| m.base != p.base || m.t_bits != t_bits)
        {
            let h = point_time(p.base, p.t).and_then(|t_i| {
                cam.camera_from_sensor(track, ego_from_sensor, t_i)
                    .map(|h| {
                        (
                            t_i,
                            *h.rotation.to_rotation_matrix().matrix(),
                            h.translation.vector,
                        )
                    })
            });
            memo = Some(Memo {
                base: p.base,
                t_bits,
                h,
            });
        }
        let Some((t_i, r, t_vec)) = memo.as_ref().and_then(|m| m.h.as_ref()) else {
            stats.no_pose += 1;
            continue;
        };
        let x = Vector3::new(p.xyz[0] as f64, p.xyz[1] as f64, p.xyz[2] as f64);
        let q = r * x + t_vec;
        // Most of a sweep is behind any one camera: cull it here, before it is stored.
        if q.z < MIN_DEPTH {
            stats.behind += 1;
            continue;
        }
        out.push(CameraPoint {
            p: q,
            t_i: *t_i,
            attrs: p.attrs,
        });
    }
}

/// Stage 2: projects camera-frame points, keeps those inside the image and writes their
/// features: `[x, y, z, attrs..., (range), (dt)]` per `layout`.
pub(crate) fn project_into<const K: usize>(
    cam: &CameraAtTc,
    points: &[CameraPoint<K>],
    layout: Layout,
    dt_feature: bool,
    out: &mut PointSet,
    stats: &mut PointStats,
) {
    for cp in points {
        let p = Point3::from(cp.p);
        match cam.model.project(&p) {
            Ok((u, v)) => {
                out.uv.push([u as f32, v as f32]);
                out.features
                    .extend([cp.p.x as f32, cp.p.y as f32, cp.p.z as f32]);
                match layout {
                    Layout::Lidar => {
                        out.features.push(cp.attrs[0]);
                        out.features.push(cp.p.norm() as f32);
                    }
                    Layout::Radar => out.features.extend_from_slice(&cp.attrs),
                }
                let dt = cam.dt(cp.t_i) as f32;
                if dt_feature {
                    out.features.push(dt);
                }
                out.dt.push(dt);
                stats.kept += 1;
            }
            Err(stalefusion_geom::ProjectError::Behind) => stats.behind += 1,
            Err(stalefusion_geom::ProjectError::Outside) => stats.outside += 1,
        }
    }
}

/// Which feature layout [`project_into`] writes.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Layout {
    /// `[x, y, z, intensity, range, dt]`.
    Lidar,
    /// `[x, y, z, rcs, snr, doppler, doppler_interval, dt]`.
    Radar,
}

/// `T_i = base + round(t * 1e9)` for a point time offset `t` (seconds) from `base`; `None`
/// for a non-finite `t` or a time before the epoch.
pub(crate) fn point_time(base: Nanos, t: f32) -> Option<Nanos> {
    if !t.is_finite() {
        return None;
    }
    let ti = base as i128 + (t as f64 * 1e9).round() as i128;
    u64::try_from(ti).ok()
}

/// The points of one LiDAR sweep as stage-1 input.
pub(crate) fn lidar_input(sweep: &LidarSweep) -> impl Iterator<Item = RawPoint<1>> + '_ {
    sweep.points.iter().map(|p| RawPoint {
        xyz: p.xyz,
        base: sweep.t_l,
        t: p.t,
        attrs: [p.intensity],
    })
}

/// A radar point of a scan at `t_r` as stage-1 input.
pub(crate) fn radar_input(t_r: Nanos, p: &RadarPoint) -> RawPoint<4> {
    RawPoint {
        xyz: p.xyz,
        base: t_r,
        t: p.t,
        attrs: [p.rcs, p.snr, p.doppler, p.doppler_interval],
    }
}

/// Moves every point of a LiDAR sweep into the camera at `T_C` and keeps those inside the
/// image, with LiDAR features (`[x, y, z, intensity, range, dt]`, `dt` only with
/// `dt_feature`). The building block of sample assembly, public for tools (e.g. `show`).
pub fn project_sweep(
    sweep: &LidarSweep,
    ego_from_lidar: &Pose,
    track: &PoseTrack,
    cam: &CameraAtTc,
    dt_feature: bool,
) -> (PointSet, PointStats) {
    let names: &'static [&'static str] = if dt_feature {
        &crate::config::LIDAR_FEATURES
    } else {
        &crate::config::LIDAR_FEATURES[..5]
    };
    let mut set = PointSet::empty(names);
    let mut stats = PointStats::default();
    let mut staged = Vec::with_capacity(sweep.points.len());
    to_camera(
        cam,
        track,
        ego_from_lidar,
        lidar_input(sweep),
        &mut staged,
        &mut stats,
    );
    project_into(
        cam,
        &staged,
        Layout::Lidar,
        dt_feature,
        &mut set,
        &mut stats,
    );
    (set, stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_geom::planar_pose;
    use stalefusion_logs::types::LidarPoint;

    #[test]
    fn point_time_rounds_and_rejects_bad_times() {
        assert_eq!(point_time(1_000, -0.000_000_5), Some(500));
        assert_eq!(point_time(1_000, f32::NAN), None);
        assert_eq!(point_time(10, -1.0), None);
    }

    #[test]
    fn sweep_of_a_static_point_lands_on_the_same_pixel_at_every_capture_time() {
        // Ego drives +x at 10 m/s; the camera looks along ego +x.
        let track = PoseTrack::from_samples(
            (0..=100)
                .map(|i| (i * 10_000_000, planar_pose(i as f64 * 0.1, 0.0, 0.0, 0.0)))
                .collect(),
        );
        let cam_rot = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            0.5, -0.5, 0.5, -0.5,
        ));
        let ego_from_camera = Pose::from_parts(nalgebra::Translation3::new(0.0, 0.0, 1.5), cam_rot);
        let model = CameraModel::from_fov(64, 48, 1.2, 0.0, 0.0);
        let t_c = 500_000_000;
        let cam = CameraAtTc::new(&track, &ego_from_camera, model, t_c).unwrap();
        let world = Point3::new(25.0, 1.0, 1.0);
        let ego_from_lidar = planar_pose(1.0, 0.0, 2.0, 0.3);
        let t_l = 550_000_000;
        let points = (0..10)
            .map(|j| {
                let t_i = t_l - j * 10_000_000;
                let world_from_lidar = track.at(t_i).unwrap() * ego_from_lidar;
                let p = world_from_lidar.inverse() * world;
                LidarPoint {
                    xyz: [p.x as f32, p.y as f32, p.z as f32],
                    intensity: 0.5,
                    t: -(j as f32) * 0.01,
                    ring: 0,
                }
            })
            .collect();
        let sweep = LidarSweep {
            name: "top".into(),
            t_l,
            points,
        };
        let (set, stats) = project_sweep(&sweep, &ego_from_lidar, &track, &cam, true);
        assert_eq!(stats.kept, 10);
        let expect = model
            .project(&(cam.camera_from_world * world))
            .expect("in view");
        for i in 0..set.len() {
            let [u, v] = set.uv[i];
            assert!((u as f64 - expect.0).abs() < 1e-3 && (v as f64 - expect.1).abs() < 1e-3);
            let dt = set.point(i)[5] as f64;
            assert!((dt - secs_between(t_c, t_l - i as u64 * 10_000_000)).abs() < 1e-6);
        }
    }
}
