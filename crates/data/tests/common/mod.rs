//! Synthetic logs with a known answer: an ego driving a circle arc (10 m/s, turning), static
//! world points seen by a spinning LiDAR and a radar, two phase-locked cameras, constant-velocity
//! agents as labels. Everything a test compares against is computed here from the analytic
//! motion, independently of the crate under test.
#![allow(dead_code)] // each test binary uses a different part

use std::collections::BTreeMap;
use std::f64::consts::{PI, TAU};
use std::path::Path;

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use stalefusion_geom::{Box3, CameraModel, Class, Nanos, Pose, planar_pose, to_nanos};
use stalefusion_logs::types::{
    CameraFrame, Label, LabelSet, LidarPoint, LidarSweep, Message, RadarPoint, RadarScan,
    Transform, names,
};
use stalefusion_logs::{LogWriter, WriterOptions};

pub const MS: Nanos = 1_000_000;
/// First sweep end is T0 + 100 ms.
pub const T0: Nanos = 2_000_000_000;
pub const PERIOD: Nanos = 100 * MS;
/// LiDAR sweep end azimuth in the ego frame (the back): θ_L.
pub const THETA_L: f64 = PI;
/// Columns per sweep (all beams of a column share a capture time).
pub const COLUMNS: u64 = 1024;

#[derive(Debug, Clone)]
pub struct Agent {
    pub track_id: u64,
    pub class: Class,
    /// Centre in the world at T0.
    pub center0: Point3<f64>,
    pub size: Vector3<f64>,
    pub yaw: f64,
    pub velocity: Vector3<f64>,
}

impl Agent {
    pub fn box_at(&self, t: Nanos) -> Box3 {
        let s = (t as f64 - T0 as f64) * 1e-9;
        Box3::upright(
            self.center0 + self.velocity * s,
            self.size,
            self.yaw,
            self.velocity,
        )
    }
}

#[derive(Debug, Clone)]
pub struct CamSpec {
    pub name: &'static str,
    /// Heading θ_C in the ego frame, radians.
    pub heading: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

#[derive(Debug, Clone)]
pub struct Spec {
    pub sweeps: u64,
    pub speed: f64,
    pub yaw_rate: f64,
    pub cameras: Vec<CamSpec>,
    pub radar: bool,
    pub second_lidar: bool,
    /// Put NaN into this many points of the first sweep.
    pub nan_points: usize,
    pub lidar_delay: Nanos,
    pub camera_delay: Nanos,
    pub radar_delay: Nanos,
    /// Extra arrival delay for (camera index, frame k).
    pub late_frames: Vec<(usize, u64, Nanos)>,
    /// Frames never written: (camera index, frame k).
    pub lost_frames: Vec<(usize, u64)>,
    pub labels: bool,
    pub agents: Vec<Agent>,
}

impl Default for Spec {
    fn default() -> Self {
        Self {
            sweeps: 12,
            speed: 10.0,
            yaw_rate: 0.2,
            cameras: vec![
                CamSpec {
                    name: "front",
                    heading: 0.0,
                    x: 1.5,
                    y: 0.0,
                    z: 1.6,
                },
                CamSpec {
                    name: "left",
                    heading: PI / 2.0,
                    x: 1.0,
                    y: 0.5,
                    z: 1.6,
                },
            ],
            radar: true,
            second_lidar: false,
            nan_points: 0,
            lidar_delay: 30 * MS,
            camera_delay: 25 * MS,
            radar_delay: 15 * MS,
            late_frames: Vec::new(),
            lost_frames: Vec::new(),
            labels: true,
            agents: default_agents(),
        }
    }
}

pub fn default_agents() -> Vec<Agent> {
    // Positions relative to the ego at T0 (ego at (100, -20), heading 0.3).
    let ego = ego_pose_with(10.0, 0.2, T0);
    let place = |x: f64, y: f64| ego * Point3::new(x, y, 0.8);
    vec![
        Agent {
            track_id: 1,
            class: Class::Car,
            center0: place(25.0, 2.0),
            size: Vector3::new(4.5, 1.9, 1.6),
            yaw: 0.5,
            velocity: Vector3::new(8.0, 2.0, 0.0),
        },
        Agent {
            track_id: 2,
            class: Class::Ped,
            center0: place(15.0, -3.0),
            size: Vector3::new(0.6, 0.6, 1.7),
            yaw: -1.0,
            velocity: Vector3::new(0.5, 1.2, 0.0),
        },
        Agent {
            track_id: 3,
            class: Class::Cyc,
            center0: place(5.0, 20.0),
            size: Vector3::new(1.8, 0.6, 1.6),
            yaw: 2.0,
            velocity: Vector3::new(-3.0, 1.0, 0.0),
        },
        // Far behind: never in view of the two cameras.
        Agent {
            track_id: 4,
            class: Class::Car,
            center0: place(-40.0, 0.0),
            size: Vector3::new(4.5, 1.9, 1.6),
            yaw: 0.0,
            velocity: Vector3::zeros(),
        },
    ]
}

/// The analytic ego pose `world <- ego`: an arc at `speed` with `yaw_rate`, from (100, -20)
/// heading 0.3 at T0.
pub fn ego_pose_with(speed: f64, yaw_rate: f64, t: Nanos) -> Pose {
    let s = (t as f64 - T0 as f64) * 1e-9;
    let psi0: f64 = 0.3;
    let (dx, dy) = if yaw_rate.abs() < 1e-12 {
        (speed * s, 0.0)
    } else {
        (
            speed / yaw_rate * (yaw_rate * s).sin(),
            speed / yaw_rate * (1.0 - (yaw_rate * s).cos()),
        )
    };
    let (c, sn) = (psi0.cos(), psi0.sin());
    planar_pose(
        100.0 + c * dx - sn * dy,
        -20.0 + sn * dx + c * dy,
        0.0,
        psi0 + yaw_rate * s,
    )
}

pub fn camera_model() -> CameraModel {
    CameraModel::from_fov(96, 64, PI / 2.0, 25e-6, 0.008)
}

/// `ego <- cam` for a camera with heading `h` (OpenCV optical frame).
pub fn camera_extrinsic(c: &CamSpec) -> Pose {
    let base = UnitQuaternion::from_quaternion(Quaternion::new(0.5, -0.5, 0.5, -0.5));
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), c.heading);
    Pose::from_parts(Translation3::new(c.x, c.y, c.z), yaw * base)
}

pub fn lidar_extrinsic() -> Pose {
    planar_pose(1.0, 0.0, 1.8, 0.05)
}

pub fn rear_lidar_extrinsic() -> Pose {
    planar_pose(-0.5, 0.0, 1.5, PI)
}

pub fn radar_extrinsic() -> Pose {
    planar_pose(3.5, 0.0, 0.5, 0.0)
}

/// Sweep end time of sweep `k`.
pub fn t_l(k: u64) -> Nanos {
    T0 + (k + 1) * PERIOD
}

/// Phase-locked camera time of frame `k`: `T_C = T_L - 0.1 (θ_L - θ_C mod 2π) / 2π`.
pub fn t_c(k: u64, heading: f64) -> Nanos {
    let d = (THETA_L - heading).rem_euclid(TAU);
    t_l(k) - to_nanos(0.1 * d / TAU)
}

/// Radar scan times: 13 Hz from T0 + 11 ms.
pub fn radar_times(spec: &Spec) -> Vec<Nanos> {
    let end = t_l(spec.sweeps - 1);
    (0..)
        .map(|j| T0 + 11 * MS + to_nanos(j as f64 / 13.0))
        .take_while(|&t| t <= end)
        .collect()
}

/// The static world points: a ring of points around the ego's mid-log position, 12-40 m away.
pub fn world_points(spec: &Spec) -> Vec<Point3<f64>> {
    let mid = ego_pose_with(spec.speed, spec.yaw_rate, t_l(spec.sweeps / 2));
    let mut out = Vec::new();
    let mut i = 0u64;
    for a in 0..180 {
        for r in 0..4 {
            for h in 0..3 {
                // A scrambled but deterministic layout.
                i = i
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let jitter = (i >> 40) as f64 / (1u64 << 24) as f64;
                let az = a as f64 * TAU / 180.0 + jitter * 0.02;
                let dist = 12.0 + r as f64 * 8.0 + jitter * 3.0;
                let z = 0.3 + h as f64 * 1.1;
                out.push(mid * Point3::new(dist * az.cos(), dist * az.sin(), z));
            }
        }
    }
    out
}

/// The capture time of a world point in sweep `k`: the column at which the spinning LiDAR
/// (azimuth increasing with time, ending at θ_L) points at it, judged from the ego at `T_L`.
pub fn capture_time(spec: &Spec, k: u64, w: &Point3<f64>) -> Nanos {
    let ego = ego_pose_with(spec.speed, spec.yaw_rate, t_l(k));
    let p = ego.inverse() * w;
    let az = p.y.atan2(p.x);
    let back = (THETA_L - az).rem_euclid(TAU) / TAU; // fraction of a period before T_L
    let col = ((1.0 - back) * COLUMNS as f64)
        .floor()
        .min((COLUMNS - 1) as f64) as u64;
    let back_ns = (COLUMNS - 1 - col) * PERIOD / COLUMNS;
    t_l(k) - back_ns
}

pub fn sensor_coords(spec: &Spec, ego_from_sensor: &Pose, t: Nanos, w: &Point3<f64>) -> [f32; 3] {
    let world_from_sensor = ego_pose_with(spec.speed, spec.yaw_rate, t) * ego_from_sensor;
    let p = world_from_sensor.inverse() * w;
    [p.x as f32, p.y as f32, p.z as f32]
}

/// Box-local offsets of the points LiDAR sees on an agent (agents with `track_id` 2 have none:
/// a box without evidence).
pub fn agent_offsets(a: &Agent) -> Vec<Vector3<f64>> {
    if a.track_id == 2 {
        return Vec::new();
    }
    let h = a.size * 0.4;
    (0..24)
        .map(|i| {
            let f = |j: u32| ((i * 7 + j * 3) % 11) as f64 / 5.0 - 1.0;
            Vector3::new(h.x * f(0), h.y * f(1), h.z * f(2))
        })
        .collect()
}

/// What LiDAR `ext` captures in sweep `k` (ending at `t_end`): `(T_i, world position at T_i,
/// intensity)` for every static world point and every point on an agent, in time order.
pub fn lidar_truth(spec: &Spec, k: u64, t_end: Nanos) -> Vec<(Nanos, Point3<f64>, f32)> {
    let mut out: Vec<(Nanos, Point3<f64>, f32)> = world_points(spec)
        .iter()
        .enumerate()
        .map(|(i, w)| {
            (
                capture_time(spec, k, w).min(t_end),
                *w,
                (i % 100) as f32 / 100.0,
            )
        })
        .collect();
    for a in &spec.agents {
        for off in agent_offsets(a) {
            let at = |t: Nanos| {
                let b = a.box_at(t);
                b.center + b.rotation * off
            };
            let ti = capture_time(spec, k, &at(t_l(k))).min(t_end);
            out.push((ti, at(ti), 0.9));
        }
    }
    out.sort_by_key(|p| p.0);
    out
}

pub fn sweep(spec: &Spec, name: &str, ext: &Pose, k: u64, t_end: Nanos) -> LidarSweep {
    let mut points: Vec<LidarPoint> = lidar_truth(spec, k, t_end)
        .iter()
        .enumerate()
        .map(|(i, (ti, w, intensity))| LidarPoint {
            xyz: sensor_coords(spec, ext, *ti, w),
            intensity: *intensity,
            t: -((t_end - ti) as f64 * 1e-9) as f32,
            ring: (i % 3) as u16,
        })
        .collect();
    if k == 0 {
        for p in points.iter_mut().take(spec.nan_points) {
            p.xyz[1] = f32::NAN;
        }
    }
    LidarSweep {
        name: name.into(),
        t_l: t_end,
        points,
    }
}

/// What the radar captures in scan `j` at `t_r`: `(T_i, world position, point)`.
pub fn radar_truth(spec: &Spec, j: usize, t_r: Nanos) -> Vec<(Nanos, Point3<f64>, RadarPoint)> {
    let ext = radar_extrinsic();
    world_points(spec)
        .iter()
        .enumerate()
        .filter(|(i, _)| (i + j).is_multiple_of(7))
        .filter_map(|(i, w)| {
            // Points spread over the last 5 ms of the scan.
            let back = (i % 6) as u64 * MS;
            let ti = t_r - back;
            let xyz = sensor_coords(spec, &ext, ti, w);
            let (x, y) = (xyz[0] as f64, xyz[1] as f64);
            if x <= 0.0 || y.atan2(x).abs() > 1.3 || x.hypot(y) > 80.0 {
                return None;
            }
            let p = RadarPoint {
                xyz,
                rcs: 5.0 + (i % 10) as f32,
                snr: 20.0,
                doppler: -1.5,
                doppler_interval: 26.0,
                t: -((back as f64) * 1e-9) as f32,
            };
            Some((ti, *w, p))
        })
        .collect()
}

pub fn radar_scan(spec: &Spec, j: usize, t_r: Nanos) -> RadarScan {
    RadarScan {
        name: "front".into(),
        t_r,
        points: radar_truth(spec, j, t_r).into_iter().map(|x| x.2).collect(),
    }
}

pub fn jpeg(model: &CameraModel) -> Vec<u8> {
    let mut rgb = image::RgbImage::new(model.width, model.height);
    for (x, y, p) in rgb.enumerate_pixels_mut() {
        *p = image::Rgb([(x * 2) as u8, (y * 3) as u8, 100]);
    }
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80)
        .encode_image(&rgb)
        .expect("encode");
    out
}

/// The agents' boxes at `t`.
pub fn labels_at(spec: &Spec, t: Nanos) -> LabelSet {
    let objects = spec
        .agents
        .iter()
        .map(|a| Label {
            track_id: a.track_id,
            class: a.class,
            box3: a.box_at(t),
        })
        .collect();
    LabelSet { t, objects }
}

/// Writes the log of `spec` to `path`.
pub fn write(spec: &Spec, path: &Path) {
    // Small chunks, so that a sweep has a chunk of its own as in full-size logs.
    let options = WriterOptions {
        chunk_size: 32 << 10,
        ..WriterOptions::default()
    };
    let mut w = LogWriter::create_with(path, options).expect("create");
    let model = camera_model();
    let mut statics = vec![
        (names::lidar_frame("top"), lidar_extrinsic()),
        (names::radar_frame("front"), radar_extrinsic()),
    ];
    if spec.second_lidar {
        statics.push((names::lidar_frame("rear"), rear_lidar_extrinsic()));
    }
    for c in &spec.cameras {
        statics.push((names::camera_frame(c.name), camera_extrinsic(c)));
    }
    let cameras: Vec<_> = spec
        .cameras
        .iter()
        .map(|c| (c.name.to_string(), model))
        .collect();
    w.write_rig(&statics, &cameras, T0 - 500 * MS).expect("rig");
    let mut meta = BTreeMap::new();
    meta.insert("primary_lidar".to_string(), "top".to_string());
    w.write_metadata("stalefusion.segment", &meta)
        .expect("meta");

    let mut msgs: Vec<(Nanos, Nanos, Message)> = Vec::new();
    // Poses at 100 Hz from T0 - 1.1 s to the last sweep + 200 ms.
    let mut t = T0 - 1_100 * MS;
    while t <= t_l(spec.sweeps - 1) + 200 * MS {
        let tf = Transform {
            t,
            parent: names::WORLD.into(),
            child: names::EGO.into(),
            pose: ego_pose_with(spec.speed, spec.yaw_rate, t),
        };
        msgs.push((t + 2 * MS, t, Message::Transform(tf)));
        t += 10 * MS;
    }
    let jpeg = jpeg(&model);
    for k in 0..spec.sweeps {
        let tl = t_l(k);
        msgs.push((
            tl + spec.lidar_delay,
            tl,
            Message::Lidar(sweep(spec, "top", &lidar_extrinsic(), k, tl)),
        ));
        if spec.second_lidar {
            let tr = tl - 3 * MS;
            msgs.push((
                tr + spec.lidar_delay,
                tr,
                Message::Lidar(sweep(spec, "rear", &rear_lidar_extrinsic(), k, tr)),
            ));
        }
        for (ci, c) in spec.cameras.iter().enumerate() {
            if spec.lost_frames.contains(&(ci, k)) {
                continue;
            }
            let tc = t_c(k, c.heading);
            let extra: Nanos = spec
                .late_frames
                .iter()
                .filter(|(i, kk, _)| *i == ci && *kk == k)
                .map(|x| x.2)
                .sum();
            let frame = CameraFrame {
                name: c.name.into(),
                t_c: tc,
                jpeg: jpeg.clone(),
            };
            msgs.push((tc + spec.camera_delay + extra, tc, Message::Camera(frame)));
        }
        if spec.labels {
            msgs.push((tl, tl, Message::Labels(labels_at(spec, tl))));
        }
    }
    if spec.radar {
        for (j, tr) in radar_times(spec).into_iter().enumerate() {
            msgs.push((
                tr + spec.radar_delay,
                tr,
                Message::Radar(radar_scan(spec, j, tr)),
            ));
        }
    }
    msgs.sort_by_key(|m| (m.0, m.1));
    for (log_time, _, m) in &msgs {
        w.write(m, *log_time).expect("write");
    }
    w.finish().expect("finish");
}

/// A temp dir with one log of `spec`.
pub fn log(spec: &Spec) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("synthetic.mcap");
    write(spec, &path);
    (dir, path)
}

/// `camera <- world` at `t` from the analytic motion.
pub fn camera_from_world(spec: &Spec, cam: &CamSpec, t: Nanos) -> Pose {
    (ego_pose_with(spec.speed, spec.yaw_rate, t) * camera_extrinsic(cam)).inverse()
}
