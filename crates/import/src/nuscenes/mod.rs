//! nuScenes → stalefusion logs: one MCAP log per scene (docs/log-format.md, "Importing
//! nuScenes", has the mapping field by field).
//!
//! - **Times**: microseconds → nanoseconds since the Unix epoch. nuScenes has capture times
//!   only, so every message's `log_time` is its `publish_time` (no arrival times; the segment
//!   metadata says `arrival_times = none`).
//! - **Poses**: `/tf` `world <- ego` from the `ego_pose` of every `sample_data` of the scene;
//!   the static `ego <- sensor` extrinsics from `calibrated_sensor` (quaternions `w, x, y, z`).
//! - **LiDAR** (`LIDAR_TOP` → `/lidar_top`, every sweep): nuScenes' LiDAR frame is x right,
//!   y forward; the log's is x forward, y left, so points are turned by -90° about z and the
//!   extrinsic with them. Intensity 0-255 → 0-1. Each point's capture time is reconstructed
//!   from its azimuth ([`ImportOptions::lidar_cut_azimuth_deg`], [`LIDAR_PERIOD_S`]): the sweep
//!   timestamp is the end of the rotation.
//! - **Cameras** (`CAM_*` → `/cam_<name>/image`): the JPEGs as they are, the capture time the
//!   image timestamp; `camera_info` from the intrinsics with no rolling shutter (nuScenes
//!   gives none).
//! - **Radars** (`RADAR_*` → `/radar_<name>`): RCS as given; Doppler = the radial component
//!   of the raw (not ego-compensated) velocity `vx, vy`, positive moving away, with no
//!   ambiguity interval (`doppler_interval = 0`); no SNR in the data (written as 0).
//! - **Labels** at the keyframes (`sample`): `vehicle.car` → Car, `vehicle.bicycle` and
//!   `vehicle.motorcycle` with `cycle.with_rider` → Cyc, `human.pedestrian.*` → Ped; the
//!   rest is left out and counted. Velocities from the neighbouring annotations (the
//!   devkit's rule: centre difference over at most 1.5 s), zero where there is none.

pub mod export;
mod pcd;
mod tables;

pub use export::{ExportOptions, ExportSummary, export_logs};
pub use pcd::{
    RawLidarPoint, RawRadarPoint, parse_lidar_bin, parse_radar_pcd, read_lidar_bin, read_radar_pcd,
    write_lidar_bin, write_radar_pcd,
};
pub use tables::{Tables, VERSIONS};

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use stalefusion_geom::{Box3, CameraModel, Class, Nanos, Pose};
use stalefusion_logs::types::{
    CameraFrame, Label, LabelSet, LidarPoint, LidarSweep, Message, RadarPoint, RadarScan,
    Transform, names,
};
use stalefusion_logs::{LogError, LogWriter};

/// One rotation of nuScenes' LiDAR (20 Hz), seconds.
pub const LIDAR_PERIOD_S: f64 = 0.05;

/// Why a dataroot or scene could not be imported. Each names the file (and token).
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// A file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A table is not the JSON of its schema.
    #[error("{}: {source}", path.display())]
    Json {
        /// The table.
        path: PathBuf,
        /// Why (with line and column).
        source: serde_json::Error,
    },
    /// A token names no row of its table.
    #[error("{}: no row with token {token}", table.display())]
    Token {
        /// The table looked in.
        table: PathBuf,
        /// The token.
        token: String,
    },
    /// A data file is malformed (a truncated `.pcd.bin`, a PCD without its fields, ...).
    #[error("{} at byte {offset}: {reason}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// Where.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// A version the import does not know.
    #[error("unknown nuScenes version {0:?}: expected one of v1.0-mini, v1.0-trainval, v1.0-test")]
    Version(String),
    /// A scene asked for is not in the tables.
    #[error("no scene named {name:?} in {version} (scenes: {known})")]
    Scene {
        /// The name asked for.
        name: String,
        /// The version.
        version: String,
        /// Some of the names there are.
        known: String,
    },
    /// An option or a log that cannot be exported (named in the message).
    #[error("{0}")]
    Invalid(String),
    /// The log could not be written.
    #[error(transparent)]
    Log(#[from] LogError),
}

/// How scenes are imported.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Where the LiDAR's rotation ends, degrees of azimuth in the (log's) LiDAR frame, x
    /// forward = 0°, counter-clockwise positive; nuScenes does not publish it, the default
    /// (180°, behind the car) is where the sweep's seam lies in its point clouds.
    pub lidar_cut_azimuth_deg: f64,
    /// The LiDAR turns clockwise seen from above (the Velodyne HDL-32E does).
    pub lidar_clockwise: bool,
    /// One rotation, seconds ([`LIDAR_PERIOD_S`] for nuScenes' 20 Hz).
    pub lidar_period_s: f64,
    /// Rewrite logs that exist.
    pub force: bool,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            lidar_cut_azimuth_deg: 180.0,
            lidar_clockwise: true,
            lidar_period_s: LIDAR_PERIOD_S,
            force: false,
        }
    }
}

/// What one scene's import wrote.
#[derive(Debug, Clone, Default)]
pub struct SceneSummary {
    /// The scene's name.
    pub name: String,
    /// The log.
    pub path: PathBuf,
    /// Messages per topic.
    pub messages: BTreeMap<String, usize>,
    /// Annotations kept per class (Car, Cyc, Ped).
    pub labels: [usize; 3],
    /// Annotations left out, per category.
    pub left_out: BTreeMap<String, usize>,
    /// The log existed and was kept.
    pub skipped: bool,
    /// Bytes written.
    pub bytes: u64,
}

/// The pose of `w, x, y, z` and a translation.
fn pose(t: &[f64; 3], q: &[f64; 4]) -> Pose {
    Pose::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3])),
    )
}

/// `lidar_nuscenes <- lidar_log`: the log's x forward is nuScenes' y.
fn nuscenes_from_log_lidar() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
}

/// A point turned by `q`.
fn turned(q: UnitQuaternion<f64>, xyz: [f32; 3]) -> [f32; 3] {
    let v = q * Vector3::new(f64::from(xyz[0]), f64::from(xyz[1]), f64::from(xyz[2]));
    [v.x as f32, v.y as f32, v.z as f32]
}

fn us(t: u64) -> Nanos {
    t.saturating_mul(1000)
}

/// A channel's modality and the log's sensor name: `CAM_FRONT_LEFT` → `front_left`.
fn sensor_name(channel: &str) -> String {
    channel
        .split_once('_')
        .map_or(channel, |(_, rest)| rest)
        .to_ascii_lowercase()
}

/// The class of a category with its attributes, `None` for the classes left out.
pub fn class_of(category: &str, attributes: &[&str]) -> Option<Class> {
    if category == "vehicle.car" {
        Some(Class::Car)
    } else if (category == "vehicle.bicycle" || category == "vehicle.motorcycle")
        && attributes.contains(&"cycle.with_rider")
    {
        Some(Class::Cyc)
    } else if category.starts_with("human.pedestrian.") {
        Some(Class::Ped)
    } else {
        None
    }
}

/// A point's capture time relative to the end of its sweep, seconds (`<= 0`), from its
/// azimuth in the log's LiDAR frame.
pub fn lidar_point_time(xyz: [f32; 3], opts: &ImportOptions) -> f32 {
    let az = f64::from(xyz[1]).atan2(f64::from(xyz[0]));
    let cut = opts.lidar_cut_azimuth_deg.to_radians();
    // The angle still to turn from the point to the cut, in the direction of rotation.
    let ahead = if opts.lidar_clockwise {
        az - cut
    } else {
        cut - az
    };
    let frac = ahead.rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU;
    (-frac * opts.lidar_period_s) as f32
}

/// The scene names of the tables, in file order.
pub fn scene_names(tables: &Tables) -> Vec<String> {
    tables.scene.rows.iter().map(|s| s.name.clone()).collect()
}

/// Imports the scenes named (all if empty) into `out/<scene>.mcap`, in parallel; a log that
/// exists is kept unless `opts.force`. `progress(done, total)` is called after each scene.
pub fn import_scenes(
    tables: &Tables,
    version: &str,
    scenes: &[String],
    out: &Path,
    opts: &ImportOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<SceneSummary>, ImportError> {
    let names = if scenes.is_empty() {
        scene_names(tables)
    } else {
        for name in scenes {
            if !tables.scene.rows.iter().any(|s| &s.name == name) {
                let mut known = scene_names(tables);
                known.truncate(8);
                return Err(ImportError::Scene {
                    name: name.clone(),
                    version: version.to_string(),
                    known: known.join(", "),
                });
            }
        }
        scenes.to_vec()
    };
    std::fs::create_dir_all(out).map_err(|source| ImportError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    let done = std::sync::atomic::AtomicUsize::new(0);
    names
        .par_iter()
        .map(|name| {
            let r = import_scene(tables, version, name, out, opts);
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(n, names.len());
            r
        })
        .collect()
}

/// Imports one scene into `out/<name>.mcap` (written to a temporary file and renamed, so an
/// interrupted import leaves nothing half-written).
pub fn import_scene(
    tables: &Tables,
    version: &str,
    name: &str,
    out: &Path,
    opts: &ImportOptions,
) -> Result<SceneSummary, ImportError> {
    let scene = tables
        .scene
        .rows
        .iter()
        .find(|s| s.name == name)
        .ok_or_else(|| ImportError::Scene {
            name: name.to_string(),
            version: version.to_string(),
            known: String::new(),
        })?;
    let path = out.join(format!("{name}.mcap"));
    let mut summary = SceneSummary {
        name: name.to_string(),
        path: path.clone(),
        ..SceneSummary::default()
    };
    if path.exists() && !opts.force {
        summary.skipped = true;
        return Ok(summary);
    }
    // The keyframes, in order.
    let mut samples = Vec::new();
    let mut token = scene.first_sample_token.clone();
    let mut seen = HashSet::new();
    while !token.is_empty() {
        if !seen.insert(token.clone()) {
            return Err(ImportError::File {
                path: tables.sample.path.clone(),
                offset: 0,
                reason: format!("scene {name}: the keyframes' `next` links loop at {token}"),
            });
        }
        let s = tables.sample.get(&token)?;
        samples.push(s);
        token = s.next.clone();
    }
    // File order, then by time (a stable sort keeps the file order of equal times).
    let mut rows: Vec<usize> = samples
        .iter()
        .flat_map(|s| tables.data_of_sample.get(&s.token).into_iter().flatten())
        .copied()
        .collect();
    rows.sort_unstable();
    let mut data: Vec<&tables::SampleData> =
        rows.iter().map(|&i| &tables.sample_data.rows[i]).collect();
    data.sort_by_key(|d| d.timestamp);

    let mut messages: Vec<(Nanos, Message)> = Vec::new();
    let mut extrinsics: BTreeMap<String, Pose> = BTreeMap::new();
    let mut cameras: BTreeMap<String, CameraModel> = BTreeMap::new();
    let mut poses_seen = HashSet::new();
    for d in data {
        let cal = tables.calibrated_sensor.get(&d.calibrated_sensor_token)?;
        let sensor = tables.sensor.get(&cal.sensor_token)?;
        let sname = sensor_name(&sensor.channel);
        let t = us(d.timestamp);
        let ego = tables.ego_pose.get(&d.ego_pose_token)?;
        if poses_seen.insert(ego.timestamp) {
            let tf = Transform {
                t: us(ego.timestamp),
                parent: names::WORLD.into(),
                child: names::EGO.into(),
                pose: pose(&ego.translation, &ego.rotation),
            };
            messages.push((tf.t, Message::Transform(tf)));
        }
        let file = tables.dataroot.join(&d.filename);
        let ego_from_sensor = pose(&cal.translation, &cal.rotation);
        match sensor.modality.as_str() {
            "lidar" => {
                let mut e = ego_from_sensor;
                e.rotation *= nuscenes_from_log_lidar();
                extrinsics.entry(names::lidar_frame(&sname)).or_insert(e);
                let turn = nuscenes_from_log_lidar().inverse();
                let points = read_lidar_bin(&file)?
                    .into_iter()
                    .map(|p| {
                        let xyz = turned(turn, p.xyz);
                        LidarPoint {
                            xyz,
                            intensity: p.intensity / 255.0,
                            t: lidar_point_time(xyz, opts),
                            ring: p.ring.clamp(0.0, f32::from(u16::MAX)) as u16,
                        }
                    })
                    .collect();
                let sweep = LidarSweep {
                    name: sname,
                    t_l: t,
                    points,
                };
                messages.push((t, Message::Lidar(sweep)));
            }
            "camera" => {
                extrinsics
                    .entry(names::camera_frame(&sname))
                    .or_insert(ego_from_sensor);
                if !cameras.contains_key(&sname) {
                    cameras.insert(
                        sname.clone(),
                        camera_model(cal, d, &tables.calibrated_sensor.path)?,
                    );
                }
                let jpeg = std::fs::read(&file).map_err(|source| ImportError::Io {
                    path: file.clone(),
                    source,
                })?;
                let frame = CameraFrame {
                    name: sname,
                    t_c: t,
                    jpeg,
                };
                messages.push((t, Message::Camera(frame)));
            }
            "radar" => {
                extrinsics
                    .entry(names::radar_frame(&sname))
                    .or_insert(ego_from_sensor);
                let points = read_radar_pcd(&file)?
                    .into_iter()
                    .map(radar_point)
                    .collect();
                let scan = RadarScan {
                    name: sname,
                    t_r: t,
                    points,
                };
                messages.push((t, Message::Radar(scan)));
            }
            _ => {}
        }
    }
    let labels = labels(tables, &samples, &mut summary)?;
    messages.extend(labels.into_iter().map(|l| (l.t, Message::Labels(l))));
    messages.sort_by_key(|(t, m)| (*t, kind_order(m)));
    write_log(
        &path,
        name,
        version,
        &extrinsics,
        &cameras,
        &messages,
        &mut summary,
    )?;
    Ok(summary)
}

/// Ties at one time: poses first (a reader interpolating at a sensor's time has them).
fn kind_order(m: &Message) -> u8 {
    match m {
        Message::Transform(_) => 0,
        Message::CameraInfo(_) => 1,
        Message::Labels(_) => 2,
        Message::Lidar(_) => 3,
        Message::Radar(_) => 4,
        Message::Camera(_) => 5,
    }
}

/// A camera's intrinsics from its calibration and its image size.
fn camera_model(
    cal: &tables::CalibratedSensor,
    d: &tables::SampleData,
    table: &Path,
) -> Result<CameraModel, ImportError> {
    let k = &cal.camera_intrinsic;
    let bad = || ImportError::File {
        path: table.to_path_buf(),
        offset: 0,
        reason: format!(
            "calibrated_sensor {}: camera_intrinsic is not 3 x 3",
            cal.token
        ),
    };
    if k.len() != 3 || k.iter().any(|r| r.len() != 3) || d.width == 0 || d.height == 0 {
        return Err(bad());
    }
    Ok(CameraModel {
        width: d.width,
        height: d.height,
        fx: k[0][0],
        fy: k[1][1],
        cx: k[0][2],
        cy: k[1][2],
        row_time_s: 0.0,
        exposure_s: 0.0,
    })
}

/// A radar detection in the log's layout: Doppler the radial part of the raw velocity.
fn radar_point(p: RawRadarPoint) -> RadarPoint {
    let r = f64::from(p.xyz[0]).hypot(f64::from(p.xyz[1]));
    let doppler = if r > 0.0 {
        (f64::from(p.vxy[0]) * f64::from(p.xyz[0]) + f64::from(p.vxy[1]) * f64::from(p.xyz[1])) / r
    } else {
        0.0
    };
    RadarPoint {
        xyz: p.xyz,
        rcs: p.rcs,
        snr: 0.0,
        doppler: doppler as f32,
        doppler_interval: 0.0,
        t: 0.0,
    }
}

/// The label sets of the keyframes, the classes mapped and the rest counted in `summary`.
fn labels(
    tables: &Tables,
    samples: &[&tables::Sample],
    summary: &mut SceneSummary,
) -> Result<Vec<LabelSet>, ImportError> {
    let mut track_ids: HashMap<&str, u64> = HashMap::new();
    let mut sets = Vec::with_capacity(samples.len());
    for s in samples {
        let mut objects = Vec::new();
        let rows = tables.annotations_of_sample.get(&s.token);
        for a in rows
            .into_iter()
            .flatten()
            .map(|&i| &tables.sample_annotation.rows[i])
        {
            let instance = tables.instance.get(&a.instance_token)?;
            let category = tables.category.get(&instance.category_token)?;
            let attributes = a
                .attribute_tokens
                .iter()
                .map(|t| tables.attribute.get(t).map(|x| x.name.as_str()))
                .collect::<Result<Vec<_>, _>>()?;
            let Some(class) = class_of(&category.name, &attributes) else {
                *summary.left_out.entry(category.name.clone()).or_default() += 1;
                continue;
            };
            summary.labels[class.index()] += 1;
            let next_id = track_ids.len() as u64 + 1;
            let track_id = *track_ids
                .entry(a.instance_token.as_str())
                .or_insert(next_id);
            let q = UnitQuaternion::from_quaternion(Quaternion::new(
                a.rotation[0],
                a.rotation[1],
                a.rotation[2],
                a.rotation[3],
            ));
            let box3 = Box3::upright(
                Point3::new(a.translation[0], a.translation[1], a.translation[2]),
                Vector3::new(a.size[1], a.size[0], a.size[2]),
                q.euler_angles().2,
                velocity(tables, a, s.timestamp)?,
            );
            objects.push(Label {
                track_id,
                class,
                box3,
            });
        }
        sets.push(LabelSet {
            t: us(s.timestamp),
            objects,
        });
    }
    Ok(sets)
}

/// The devkit's box velocity: the centre difference between the previous and next
/// annotations (or this one and the one neighbour there is) over at most 1.5 s; zero without.
fn velocity(
    tables: &Tables,
    a: &tables::SampleAnnotation,
    t: u64,
) -> Result<Vector3<f64>, ImportError> {
    let at = |token: &str| -> Result<Option<([f64; 3], u64)>, ImportError> {
        if token.is_empty() {
            return Ok(None);
        }
        let n = tables.sample_annotation.get(token)?;
        Ok(Some((
            n.translation,
            tables.sample.get(&n.sample_token)?.timestamp,
        )))
    };
    let here = (a.translation, t);
    let (first, last) = match (at(&a.prev)?, at(&a.next)?) {
        (Some(p), Some(n)) => (p, n),
        (Some(p), None) => (p, here),
        (None, Some(n)) => (here, n),
        (None, None) => return Ok(Vector3::zeros()),
    };
    let dt = (last.1 as f64 - first.1 as f64) * 1e-6;
    if !(dt > 0.0 && dt <= 1.5) {
        return Ok(Vector3::zeros());
    }
    Ok(Vector3::new(
        (last.0[0] - first.0[0]) / dt,
        (last.0[1] - first.0[1]) / dt,
        (last.0[2] - first.0[2]) / dt,
    ))
}

fn write_log(
    path: &Path,
    name: &str,
    version: &str,
    extrinsics: &BTreeMap<String, Pose>,
    cameras: &BTreeMap<String, CameraModel>,
    messages: &[(Nanos, Message)],
    summary: &mut SceneSummary,
) -> Result<(), ImportError> {
    let mut w = LogWriter::create(path)?;
    let t0 = messages.first().map_or(0, |(t, _)| *t);
    let statics: Vec<(String, Pose)> = extrinsics.iter().map(|(k, v)| (k.clone(), *v)).collect();
    let cams: Vec<(String, CameraModel)> = cameras.iter().map(|(k, v)| (k.clone(), *v)).collect();
    w.write_rig(&statics, &cams, t0)?;
    let mut meta = BTreeMap::new();
    for (k, v) in [
        ("source", "nuscenes"),
        ("version", version),
        ("scene", name),
        ("primary_lidar", "top"),
        ("arrival_times", "none"),
    ] {
        meta.insert(k.to_string(), v.to_string());
    }
    w.write_metadata("stalefusion.segment", &meta)?;
    for (t, m) in messages {
        *summary.messages.entry(m.topic()).or_default() += 1;
        w.write(m, *t)?;
    }
    w.finish()?;
    summary.bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    Ok(())
}
