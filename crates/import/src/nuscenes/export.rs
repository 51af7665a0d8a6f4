//! Logs written back out as a nuScenes dataroot (v1.0 schema: the thirteen JSON tables,
//! `.pcd.bin` LiDAR sweeps, binary radar `.pcd`, the JPEGs as they are), so that simulated
//! data can be read by nuScenes tools (the devkit) and imported back to check the import
//! against the simulator's truth. The inverse of [`super::import_scene`], field by field
//! (docs/log-format.md, "Exporting to nuScenes"); what the schema has no place for is left
//! out: per-point LiDAR times, radar SNR and Doppler interval, rolling-shutter timing, arrival
//! times, and LiDARs other than the primary one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use stalefusion_geom::{Class, Nanos, Pose};
use stalefusion_logs::types::{LabelSet, names};
use stalefusion_logs::{IndexEntry, LogReader};

use super::pcd::{RawLidarPoint, RawRadarPoint, write_lidar_bin, write_radar_pcd};
use super::{ImportError, nuscenes_from_log_lidar, turned};

/// How logs are exported.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// The version directory written (`v1.0-mini`, ...).
    pub version: String,
    /// Every how many primary LiDAR sweeps a keyframe (a `sample` with annotations) is made:
    /// 5 turns a 10 Hz LiDAR into nuScenes' 2 Hz keyframes.
    pub keyframe_every: usize,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self {
            version: "v1.0-mini".into(),
            keyframe_every: 5,
        }
    }
}

/// What an export wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ExportSummary {
    /// Scenes (one per log).
    pub scenes: usize,
    /// Keyframes.
    pub samples: usize,
    /// Sensor readings (LiDAR sweeps, images, radar scans).
    pub sample_data: usize,
    /// Boxes at keyframes.
    pub annotations: usize,
}

/// The nuScenes category and attribute names of a class.
fn category_of(class: Class) -> (&'static str, &'static [&'static str]) {
    match class {
        Class::Car => ("vehicle.car", &[]),
        Class::Cyc => ("vehicle.bicycle", &["cycle.with_rider"]),
        Class::Ped => ("human.pedestrian.adult", &[]),
    }
}

/// Nanoseconds to nuScenes' microseconds, rounded.
fn to_us(t: Nanos) -> u64 {
    t.saturating_add(500) / 1000
}

fn quat(p: &Pose) -> [f64; 4] {
    let q = p.rotation.quaternion();
    [q.w, q.i, q.j, q.k]
}

fn trans(p: &Pose) -> [f64; 3] {
    let t = p.translation.vector;
    [t.x, t.y, t.z]
}

/// The tables being gathered, and a token counter.
#[derive(Default)]
struct Writer {
    tables: BTreeMap<&'static str, Vec<Value>>,
    /// The `sensor` token of each channel (shared by the scenes).
    sensors: BTreeMap<String, String>,
    next: u64,
    summary: ExportSummary,
}

impl Writer {
    fn token(&mut self) -> String {
        self.next += 1;
        format!("{:032x}", self.next)
    }

    fn push(&mut self, table: &'static str, row: Value) {
        self.tables.entry(table).or_default().push(row);
    }
}

/// Exports each log as one scene (named by its file stem) of a dataroot at `root`; the tables
/// are written last, each to a temporary file and renamed. Errors name the log.
pub fn export_logs(
    logs: &[PathBuf],
    root: &Path,
    opts: &ExportOptions,
) -> Result<ExportSummary, ImportError> {
    if opts.keyframe_every == 0 {
        return Err(ImportError::Invalid("keyframe_every must be >= 1".into()));
    }
    let mut w = Writer::default();
    let fixed_categories: Vec<(String, Class)> =
        Class::ALL.iter().map(|&c| (w.token(), c)).collect();
    let with_rider = w.token();
    for (token, class) in &fixed_categories {
        let row = json!({"token": token, "name": category_of(*class).0, "description": ""});
        w.push("category", row);
    }
    w.push(
        "attribute",
        json!({"token": with_rider, "name": "cycle.with_rider", "description": ""}),
    );
    for (i, level) in ["v0-40", "v40-60", "v60-80", "v80-100"].iter().enumerate() {
        let row = json!({"token": (i + 1).to_string(), "level": level, "description": ""});
        w.push("visibility", row);
    }
    let mut log_tokens = Vec::new();
    for path in logs {
        let reader = LogReader::open(path)?;
        let scene = path
            .file_stem()
            .map_or_else(|| "scene".into(), |s| s.to_string_lossy().into_owned());
        let cats = Categories {
            classes: &fixed_categories,
            with_rider: &with_rider,
        };
        log_tokens.push(export_scene(&reader, &scene, root, opts, &cats, &mut w)?);
    }
    let map = json!({"token": "map", "log_tokens": log_tokens, "category": "semantic_prior",
        "filename": ""});
    w.push("map", map);
    let dir = root.join(&opts.version);
    create_dir(&dir)?;
    for table in [
        "attribute",
        "calibrated_sensor",
        "category",
        "ego_pose",
        "instance",
        "log",
        "map",
        "sample",
        "sample_annotation",
        "sample_data",
        "scene",
        "sensor",
        "visibility",
    ] {
        let rows = w.tables.remove(table).unwrap_or_default();
        let text = serde_json::to_string_pretty(&Value::Array(rows))
            .map_err(|e| ImportError::Invalid(format!("table {table}: {e}")))?;
        write_atomic(&dir.join(format!("{table}.json")), text.as_bytes())?;
    }
    Ok(w.summary)
}

/// The category tokens of the classes and the with-rider attribute's.
struct Categories<'a> {
    classes: &'a [(String, Class)],
    with_rider: &'a str,
}

fn create_dir(dir: &Path) -> Result<(), ImportError> {
    std::fs::create_dir_all(dir).map_err(|source| ImportError::Io {
        path: dir.to_path_buf(),
        source,
    })
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ImportError> {
    stalefusion_logs::atomic::write_atomic(path, bytes).map_err(|source| ImportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// One log as one scene; returns its `log` token.
fn export_scene(
    reader: &LogReader,
    scene: &str,
    root: &Path,
    opts: &ExportOptions,
    cats: &Categories<'_>,
    w: &mut Writer,
) -> Result<String, ImportError> {
    let bad = |what: String| ImportError::Invalid(format!("{}: {what}", reader.path().display()));
    let lidars = reader.lidars();
    let primary = reader
        .primary_lidar()
        .map(str::to_string)
        .filter(|n| lidars.contains(n))
        .or_else(|| lidars.first().cloned())
        .ok_or_else(|| bad("no LiDAR".into()))?;
    let track = reader.ego_track();
    let pose_at = |t: Nanos| {
        track
            .at(t)
            .ok_or_else(|| bad(format!("no ego pose at {t} ns")))
    };
    let extrinsic = |frame: String| {
        reader
            .extrinsic(&frame)
            .ok_or_else(|| bad(format!("no extrinsic ego <- {frame}")))
    };

    // Keyframes: every n-th primary sweep that has a label set at its T_L.
    let sweeps = reader.lidar_sweeps(&primary);
    let mut keyframes: Vec<(Nanos, LabelSet)> = Vec::new();
    for e in sweeps.iter().step_by(opts.keyframe_every) {
        if let Some(l) = reader.labels_closest(e.publish_time)?
            && l.t.abs_diff(e.publish_time) < 1_000_000
        {
            keyframes.push((e.publish_time, l));
        }
    }
    if keyframes.is_empty() {
        return Err(bad("no labelled sweep to make a keyframe of".into()));
    }
    let log_token = w.token();
    w.push(
        "log",
        json!({"token": log_token, "logfile": scene, "vehicle": "stalefusion-sim",
        "date_captured": "", "location": "simulation"}),
    );
    let scene_token = w.token();
    let sample_tokens: Vec<String> = keyframes.iter().map(|_| w.token()).collect();
    for (i, (t, _)) in keyframes.iter().enumerate() {
        let at = |j: Option<usize>| j.and_then(|j| sample_tokens.get(j)).cloned();
        let row = json!({"token": sample_tokens[i], "timestamp": to_us(*t),
            "prev": at(i.checked_sub(1)).unwrap_or_default(), "next": at(Some(i + 1)).unwrap_or_default(),
            "scene_token": scene_token});
        w.push("sample", row);
    }
    let key_times: Vec<Nanos> = keyframes.iter().map(|(t, _)| *t).collect();
    w.push(
        "scene",
        json!({"token": scene_token, "name": scene, "description": "", "log_token": log_token,
        "nbr_samples": keyframes.len(), "first_sample_token": sample_tokens[0],
        "last_sample_token": sample_tokens[sample_tokens.len() - 1]}),
    );
    w.summary.scenes += 1;
    w.summary.samples += keyframes.len();

    // LIDAR_TOP: the primary LiDAR, turned into nuScenes' x right, y forward.
    let turn = nuscenes_from_log_lidar();
    let mut ego_from_lidar = extrinsic(names::lidar_frame(&primary))?;
    ego_from_lidar.rotation *= turn.inverse();
    let ch = Channel {
        scene,
        name: "LIDAR_TOP".into(),
        modality: "lidar",
        ego_from_sensor: ego_from_lidar,
        intrinsic: Vec::new(),
        ext: "pcd.bin",
        size: (0, 0),
    };
    let keys = Keys {
        times: &key_times,
        tokens: &sample_tokens,
    };
    let lidar_file = |e: &IndexEntry| -> Result<Vec<u8>, ImportError> {
        let points: Vec<RawLidarPoint> = reader
            .lidar_sweep(e)?
            .points
            .iter()
            .map(|p| RawLidarPoint {
                xyz: turned(turn, p.xyz),
                intensity: p.intensity * 255.0,
                ring: f32::from(p.ring),
            })
            .collect();
        Ok(write_lidar_bin(&points))
    };
    write_channel(&ch, sweeps, &keys, root, &pose_at, &lidar_file, w)?;

    for name in reader.cameras() {
        let Some(info) = reader.camera_info(&name)? else {
            return Err(bad(format!("camera {name}: no calibration")));
        };
        let m = info.model;
        let ch = Channel {
            scene,
            name: format!("CAM_{}", name.to_ascii_uppercase()),
            modality: "camera",
            ego_from_sensor: extrinsic(names::camera_frame(&name))?,
            intrinsic: m.k().chunks(3).map(<[f64]>::to_vec).collect(),
            ext: "jpg",
            size: (m.width, m.height),
        };
        let jpeg = |e: &IndexEntry| Ok(reader.camera_frame(e)?.jpeg);
        let frames = reader.camera_frames(&name);
        write_channel(&ch, frames, &keys, root, &pose_at, &jpeg, w)?;
    }

    for name in reader.radars() {
        let ch = Channel {
            scene,
            name: format!("RADAR_{}", name.to_ascii_uppercase()),
            modality: "radar",
            ego_from_sensor: extrinsic(names::radar_frame(&name))?,
            intrinsic: Vec::new(),
            ext: "pcd",
            size: (0, 0),
        };
        let radar_file = |e: &IndexEntry| -> Result<Vec<u8>, ImportError> {
            let points: Vec<RawRadarPoint> = reader
                .radar_scan(e)?
                .points
                .iter()
                .map(|p| {
                    // The Doppler is radial: the velocity along the line of sight.
                    let r = p.xyz[0].hypot(p.xyz[1]);
                    let (ux, uy) = if r > 0.0 {
                        (p.xyz[0] / r, p.xyz[1] / r)
                    } else {
                        (0.0, 0.0)
                    };
                    RawRadarPoint {
                        xyz: p.xyz,
                        rcs: p.rcs,
                        vxy: [p.doppler * ux, p.doppler * uy],
                    }
                })
                .collect();
            Ok(write_radar_pcd(&points))
        };
        let scans = reader.radar_scans(&name);
        write_channel(&ch, scans, &keys, root, &pose_at, &radar_file, w)?;
    }

    annotations(&keyframes, &sample_tokens, cats, w);
    Ok(log_token)
}

/// A sensor channel of a scene and its calibration.
struct Channel<'a> {
    scene: &'a str,
    name: String,
    modality: &'static str,
    ego_from_sensor: Pose,
    intrinsic: Vec<Vec<f64>>,
    /// File extension of its readings.
    ext: &'static str,
    /// Image size (cameras), pixels; 0 otherwise.
    size: (u32, u32),
}

/// A scene's keyframes: their times and `sample` tokens.
struct Keys<'a> {
    times: &'a [Nanos],
    tokens: &'a [String],
}

/// Writes a channel's sensor and calibration rows, then reading by reading (one message of
/// the log each, converted by `file_of`) its file and its `sample_data` and `ego_pose` rows.
/// The reading closest to each keyframe is that keyframe's own (`is_key_frame`); every
/// reading belongs to its closest keyframe.
fn write_channel(
    ch: &Channel<'_>,
    readings: &[IndexEntry],
    keys: &Keys<'_>,
    root: &Path,
    pose_at: &dyn Fn(Nanos) -> Result<Pose, ImportError>,
    file_of: &dyn Fn(&IndexEntry) -> Result<Vec<u8>, ImportError>,
    w: &mut Writer,
) -> Result<(), ImportError> {
    let sensor_token = match w.sensors.get(&ch.name) {
        Some(token) => token.clone(),
        None => {
            let token = w.token();
            let row = json!({"token": token, "channel": ch.name, "modality": ch.modality});
            w.push("sensor", row);
            w.sensors.insert(ch.name.clone(), token.clone());
            token
        }
    };
    let cal_token = w.token();
    let e = &ch.ego_from_sensor;
    w.push(
        "calibrated_sensor",
        json!({"token": cal_token, "sensor_token": sensor_token, "translation": trans(e),
        "rotation": quat(e), "camera_intrinsic": ch.intrinsic}),
    );
    let key_times = keys.times;
    let closest_key = |t: Nanos| {
        (0..key_times.len())
            .min_by_key(|&k| key_times[k].abs_diff(t))
            .unwrap_or(0)
    };
    // The reading closest to each keyframe is its own.
    let mut own = vec![None; key_times.len()];
    for (i, r) in readings.iter().enumerate() {
        let (t, k) = (r.publish_time, closest_key(r.publish_time));
        if own[k].is_none_or(|j: usize| {
            readings[j].publish_time.abs_diff(key_times[k]) > t.abs_diff(key_times[k])
        }) {
            own[k] = Some(i);
        }
    }
    let tokens: Vec<String> = readings.iter().map(|_| w.token()).collect();
    for (i, r) in readings.iter().enumerate() {
        let k = closest_key(r.publish_time);
        let key = own[k] == Some(i);
        let us = to_us(r.publish_time);
        let dir = if key { "samples" } else { "sweeps" };
        let rel = format!(
            "{dir}/{}/{}__{}__{us}.{}",
            ch.name, ch.scene, ch.name, ch.ext
        );
        let file = root.join(&rel);
        if let Some(parent) = file.parent() {
            create_dir(parent)?;
        }
        write_atomic(&file, &file_of(r)?)?;
        let pose = pose_at(r.publish_time)?;
        let pose_token = w.token();
        w.push(
            "ego_pose",
            json!({"token": pose_token, "timestamp": us, "translation": trans(&pose),
            "rotation": quat(&pose)}),
        );
        let at = |j: Option<usize>| j.and_then(|j| tokens.get(j)).cloned().unwrap_or_default();
        w.push(
            "sample_data",
            json!({"token": tokens[i], "sample_token": keys.tokens[k],
            "ego_pose_token": pose_token, "calibrated_sensor_token": cal_token, "timestamp": us,
            "fileformat": ch.ext.split('.').next().unwrap_or(ch.ext), "is_key_frame": key,
            "height": ch.size.1, "width": ch.size.0, "filename": rel,
            "prev": at(i.checked_sub(1)), "next": at(Some(i + 1))}),
        );
        w.summary.sample_data += 1;
    }
    Ok(())
}

/// The keyframes' boxes: one `instance` per track, one `sample_annotation` per box, linked
/// in time (`prev`, `next`). Point counts are not computed (written as 0).
fn annotations(
    keyframes: &[(Nanos, LabelSet)],
    sample_tokens: &[String],
    cats: &Categories<'_>,
    w: &mut Writer,
) {
    // Per track: (instance token, class, annotation tokens in time order).
    let mut tracks: BTreeMap<u64, (String, Class, Vec<String>)> = BTreeMap::new();
    let mut rows = Vec::new();
    for (k, (_, set)) in keyframes.iter().enumerate() {
        for l in &set.objects {
            let token = w.token();
            let entry = match tracks.get_mut(&l.track_id) {
                Some(e) => e,
                None => {
                    let instance = w.token();
                    tracks
                        .entry(l.track_id)
                        .or_insert((instance, l.class, Vec::new()))
                }
            };
            entry.2.push(token.clone());
            let b = &l.box3;
            let (_, attributes) = category_of(l.class);
            let attribute_tokens: Vec<&str> = attributes.iter().map(|_| cats.with_rider).collect();
            let q = b.rotation.quaternion();
            rows.push(json!({"token": token, "sample_token": sample_tokens[k],
                "instance_token": entry.0, "visibility_token": "4",
                "attribute_tokens": attribute_tokens,
                "translation": [b.center.x, b.center.y, b.center.z],
                "size": [b.size.y, b.size.x, b.size.z],
                "rotation": [q.w, q.i, q.j, q.k],
                "num_lidar_pts": 0, "num_radar_pts": 0, "prev": "", "next": ""}));
        }
    }
    let mut links: BTreeMap<String, (String, String)> = BTreeMap::new();
    for (instance, class, anns) in tracks.values() {
        for (i, a) in anns.iter().enumerate() {
            let prev = i
                .checked_sub(1)
                .map(|j| anns[j].clone())
                .unwrap_or_default();
            let next = anns.get(i + 1).cloned().unwrap_or_default();
            links.insert(a.clone(), (prev, next));
        }
        let category = cats
            .classes
            .iter()
            .find(|(_, c)| c == class)
            .map(|(t, _)| t.clone())
            .unwrap_or_default();
        let row = json!({"token": instance, "category_token": category,
            "nbr_annotations": anns.len(), "first_annotation_token": anns[0],
            "last_annotation_token": anns[anns.len() - 1]});
        w.push("instance", row);
    }
    for mut row in rows {
        let token = row["token"].as_str().unwrap_or_default().to_string();
        if let Some((prev, next)) = links.get(&token) {
            row["prev"] = json!(prev);
            row["next"] = json!(next);
        }
        w.push("sample_annotation", row);
        w.summary.annotations += 1;
    }
}
