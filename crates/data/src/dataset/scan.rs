//! Scanning a log at open: what the dataset keeps of it (sensors, extrinsics, camera models,
//! sweep times) and which (sweep, camera) pairs the mode can assemble. Only indexes and a few
//! small messages are read; nothing proportional to the log.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use stalefusion_geom::pose::MAX_EXTRAPOLATION_NS;
use stalefusion_geom::{CameraModel, Nanos, Pose, PoseTrack};
use stalefusion_logs::types::names;
use stalefusion_logs::{IndexEntry, LogReader};

use crate::config::{LabelTiming, MAX_LABEL_GAP_S, Mode, SampleConfig};

/// Assumed LiDAR period when a log has a single sweep, ns (10 Hz).
pub(super) const DEFAULT_PERIOD_NS: Nanos = 100_000_000;

/// A LiDAR or radar of a log with its extrinsic `ego <- sensor`.
#[derive(Debug, Clone)]
pub(super) struct Sensor {
    pub(super) name: String,
    pub(super) ego_from_sensor: Pose,
}

/// A camera of a log: intrinsics, extrinsic `ego <- camera`, phase lock.
#[derive(Debug, Clone)]
pub(super) struct Camera {
    pub(super) name: String,
    pub(super) model: CameraModel,
    pub(super) ego_from_camera: Pose,
    /// Phase lock `T_L - T_C` of this camera's synchronized frames, ns (median over the log).
    pub(super) phase_ns: Nanos,
    /// Median frame period, ns (the LiDAR's where the log has a single frame).
    pub(super) period_ns: Nanos,
}

/// What the dataset keeps of a log between samples.
#[derive(Debug)]
pub(super) struct LogMeta {
    pub(super) path: PathBuf,
    /// LiDARs with extrinsics; `lidars[primary]` keys the samples.
    pub(super) lidars: Vec<Sensor>,
    pub(super) primary: usize,
    pub(super) radars: Vec<Sensor>,
    pub(super) cameras: Vec<Camera>,
    /// `T_L` of every primary sweep, in index order.
    pub(super) sweeps: Vec<Nanos>,
    /// Median primary sweep period, ns.
    pub(super) period_ns: Nanos,
    /// `world <- ego`, decoded when the log is first sampled.
    pub(super) track: OnceLock<Arc<PoseTrack>>,
    pub(super) labeled: bool,
}

/// The median difference of sorted times.
pub(super) fn median_gap(t: &[Nanos]) -> Option<Nanos> {
    let mut gaps: Vec<Nanos> = t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|&g| g > 0)
        .collect();
    if gaps.is_empty() {
        return None;
    }
    gaps.sort_unstable();
    Some(gaps[gaps.len() / 2])
}

/// The newest entry captured at or before `t` (the first to arrive among equal capture times).
pub(super) fn newest_at_or_before(entries: &[IndexEntry], t: Nanos) -> Option<IndexEntry> {
    let i = entries.partition_point(|e| e.publish_time <= t);
    let p = entries.get(i.checked_sub(1)?)?.publish_time;
    entries
        .get(entries.partition_point(|e| e.publish_time < p))
        .copied()
}

/// The newest frame captured at or before `t_l`, if it is less than one LiDAR period older:
/// the frame of the sweep's own cycle when the camera is triggered by the LiDAR (its phase is
/// measured on these).
fn cycle_frame(frames: &[IndexEntry], t_l: Nanos, period: Nanos) -> Option<IndexEntry> {
    newest_at_or_before(frames, t_l).filter(|e| t_l - e.publish_time < period)
}

/// The camera frame phase-locked to the sweep ending at `t_l`: the frame captured closest to
/// `t_l` less the camera's phase, if it is within half the shorter of the LiDAR and camera
/// periods (else it was lost, or a camera slower than the LiDAR skipped this sweep).
pub(super) fn sync_frame(
    reader: &LogReader,
    cam: &Camera,
    t_l: Nanos,
    lidar_period: Nanos,
) -> Option<IndexEntry> {
    let want = t_l.saturating_sub(cam.phase_ns);
    let topic = names::camera_image_topic(&cam.name);
    closest_within(reader, &topic, want, lidar_period.min(cam.period_ns) / 2)
}

/// Where the labels of a sweep come from, as indices into the log's label sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum LabelSource {
    /// The label set within half a LiDAR period of `T_L` (a keyframe).
    Keyframe(usize),
    /// The label sets just before and just after `T_L`, interpolated to it.
    Between(usize, usize),
}

/// The labels of the sweep ending at `t_l` under `timing`: the closest label set if it lies
/// within half a LiDAR period; with interpolated timing, else the two sets around `t_l` if
/// they are at most [`MAX_LABEL_GAP_S`] apart; `None` otherwise. `sets` are sorted by time.
pub(super) fn label_source(
    sets: &[IndexEntry],
    t_l: Nanos,
    period: Nanos,
    timing: LabelTiming,
) -> Option<LabelSource> {
    let i = sets.partition_point(|e| e.publish_time < t_l);
    let gap = |j: usize| sets[j].publish_time.abs_diff(t_l);
    let closest = match (i.checked_sub(1), (i < sets.len()).then_some(i)) {
        (Some(b), Some(a)) => Some(if gap(a) < gap(b) { a } else { b }),
        (b, a) => b.or(a),
    };
    if let Some(k) = closest.filter(|&k| gap(k) < period / 2) {
        return Some(LabelSource::Keyframe(k));
    }
    let (b, a) = (i.checked_sub(1)?, i);
    let span = sets.get(a)?.publish_time - sets[b].publish_time;
    (timing == LabelTiming::Interpolated && span as f64 <= MAX_LABEL_GAP_S * 1e9)
        .then_some(LabelSource::Between(b, a))
}

/// `t + s` seconds, saturating at the ends of the time range.
pub(super) fn shift(t: Nanos, s: f64) -> Nanos {
    let v = t as f64 + s * 1e9;
    if v <= 0.0 {
        0
    } else if v >= u64::MAX as f64 {
        u64::MAX
    } else {
        (t as i128 + (s * 1e9).round() as i128).clamp(0, u64::MAX as i128) as Nanos
    }
}

pub(super) fn closest_within(
    reader: &LogReader,
    topic: &str,
    t: Nanos,
    tol: Nanos,
) -> Option<IndexEntry> {
    reader
        .closest(topic, t)
        .filter(|e| e.publish_time.abs_diff(t) <= tol)
}

/// The static extrinsics `ego <- frame` published at the start of `/tf` (capture time 0 or
/// the first pose time), decoding only those messages.
pub(super) fn static_extrinsics(reader: &LogReader, first_pose: Nanos) -> BTreeMap<String, Pose> {
    let mut out = BTreeMap::new();
    for e in reader.topic_index(names::TF) {
        if e.publish_time > first_pose {
            break;
        }
        if let Ok(tf) = reader.transform(e)
            && tf.parent == names::EGO
        {
            out.insert(tf.child, tf.pose);
        }
    }
    out
}

/// What a log contributes: its metadata and sample keys `(sweep, camera)`, plus notes.
pub(super) type Scanned = (LogMeta, Vec<(u32, u16)>, Vec<String>);

/// Scans a log; on failure the reason includes the notes gathered before it.
pub(super) fn scan_log(path: &Path, cfg: &SampleConfig) -> std::result::Result<Scanned, String> {
    let mut notes = Vec::new();
    match scan_log_into(path, cfg, &mut notes) {
        Ok((meta, keys)) => Ok((meta, keys, notes)),
        Err(reason) if notes.is_empty() => Err(reason),
        Err(reason) => Err(format!("{reason} ({})", notes.join("; "))),
    }
}

/// Reads what samples of a log need (sensors with their extrinsics, cameras with their
/// calibration and phase, the primary LiDAR's sweeps) and which `(sweep, camera)` keys the
/// configured mode can assemble.
pub(super) fn scan_log_into(
    path: &Path,
    cfg: &SampleConfig,
    notes: &mut Vec<String>,
) -> std::result::Result<(LogMeta, Vec<(u32, u16)>), String> {
    let reader = LogReader::open(path).map_err(|e| e.to_string())?;
    notes.extend(reader.damage().iter().map(|d| d.to_string()));
    if matches!(cfg.mode, Mode::OnVehicle { .. }) && !reader.has_arrival_times() {
        return Err(
            "the log has capture times only (segment metadata arrival_times = none, \
                    as an imported dataset has): the on-vehicle mode replays arrival times; \
                    use the synchronized, stale or augmented modes"
                .into(),
        );
    }
    // Opening must not decode the whole of /tf (its messages are spread over every chunk):
    // the pose span comes from the index, the static extrinsics from the start of /tf, and
    // the ego track is decoded when the log is first sampled.
    let tf = reader.topic_index(names::TF);
    let pose_times: Vec<Nanos> = tf
        .iter()
        .map(|e| e.publish_time)
        .filter(|&t| t > 0)
        .collect();
    let (Some(&first_pose), Some(&last_pose)) = (pose_times.first(), pose_times.last()) else {
        return Err("no ego poses (world <- ego) on /tf".into());
    };
    let statics = static_extrinsics(&reader, first_pose);
    let extrinsic = |frame: &str| {
        statics
            .get(frame)
            .copied()
            .or_else(|| reader.extrinsic(frame))
    };
    let lidars = with_extrinsics(
        reader.lidars(),
        names::lidar_frame,
        "LiDAR",
        &extrinsic,
        notes,
    );
    if lidars.is_empty() {
        return Err("no LiDAR topic with an extrinsic (samples are made per LiDAR sweep)".into());
    }
    let radars = with_extrinsics(
        reader.radars(),
        names::radar_frame,
        "radar",
        &extrinsic,
        notes,
    );
    if radars.is_empty() {
        notes.push("no radar topic: samples have no radar points".into());
    }
    let primary = reader
        .primary_lidar()
        .and_then(|n| lidars.iter().position(|l| l.name == n))
        .unwrap_or(0);
    let sweeps: Vec<Nanos> = reader
        .lidar_sweeps(&lidars[primary].name)
        .iter()
        .map(|e| e.publish_time)
        .collect();
    let period_ns = median_gap(&sweeps).unwrap_or(DEFAULT_PERIOD_NS);
    let cameras = usable_cameras(&reader, cfg, &sweeps, period_ns, &extrinsic, notes);
    if cameras.is_empty() {
        return Err("no usable camera (calibration, extrinsic and frames)".into());
    }
    let covered =
        |t: Nanos| t + MAX_EXTRAPOLATION_NS >= first_pose && t <= last_pose + MAX_EXTRAPOLATION_NS;
    let timeline = Timeline {
        lidar_topic: names::lidar_topic(&lidars[primary].name),
        sweeps: &sweeps,
        period_ns,
        cameras: &cameras,
    };
    let keys = sample_keys(&reader, cfg, &timeline, covered, notes);
    let meta = LogMeta {
        path: path.to_path_buf(),
        lidars,
        primary,
        radars,
        cameras,
        sweeps,
        period_ns,
        track: OnceLock::new(),
        labeled: !reader.labels().is_empty(),
    };
    Ok((meta, keys))
}

/// The sensors of `list` whose extrinsic `ego <- frame(name)` the log has; the others are
/// left out with a note.
fn with_extrinsics(
    list: Vec<String>,
    frame: fn(&str) -> String,
    kind: &str,
    extrinsic: &dyn Fn(&str) -> Option<Pose>,
    notes: &mut Vec<String>,
) -> Vec<Sensor> {
    let mut out = Vec::new();
    for name in list {
        match extrinsic(&frame(&name)) {
            Some(p) => out.push(Sensor {
                name,
                ego_from_sensor: p,
            }),
            None => notes.push(format!(
                "{kind} {name}: no extrinsic ego <- {} on /tf; left out",
                frame(&name)
            )),
        }
    }
    out
}

/// The configured cameras that have a calibration, an extrinsic and frames phase-locked to
/// the sweeps, each with its median phase `T_L - T_C`; the others are left out with a note.
fn usable_cameras(
    reader: &LogReader,
    cfg: &SampleConfig,
    sweeps: &[Nanos],
    period_ns: Nanos,
    extrinsic: &dyn Fn(&str) -> Option<Pose>,
    notes: &mut Vec<String>,
) -> Vec<Camera> {
    let mut cameras = Vec::new();
    let in_log = reader.cameras();
    for want in &cfg.cameras {
        if !in_log.contains(want) {
            notes.push(format!("camera {want} (from the config) is not in the log"));
        }
    }
    for name in in_log {
        if !cfg.cameras.is_empty() && !cfg.cameras.contains(&name) {
            continue;
        }
        let info = match reader.camera_info(&name) {
            Ok(Some(i)) => i,
            Ok(None) => {
                notes.push(format!("camera {name}: no calibration; left out"));
                continue;
            }
            Err(e) => {
                notes.push(format!(
                    "camera {name}: calibration unreadable ({e}); left out"
                ));
                continue;
            }
        };
        let Some(ego_from_camera) = extrinsic(&names::camera_frame(&name)) else {
            notes.push(format!(
                "camera {name}: no extrinsic ego <- {} on /tf; left out",
                names::camera_frame(&name)
            ));
            continue;
        };
        let frames = reader.camera_frames(&name);
        let mut phases: Vec<Nanos> = sweeps
            .iter()
            .filter_map(|&t_l| cycle_frame(frames, t_l, period_ns).map(|e| t_l - e.publish_time))
            .collect();
        if phases.is_empty() {
            notes.push(format!(
                "camera {name}: no frame within one LiDAR period before any sweep end; left out"
            ));
            continue;
        }
        phases.sort_unstable();
        let times: Vec<Nanos> = frames.iter().map(|e| e.publish_time).collect();
        cameras.push(Camera {
            name,
            model: match cfg.image_size {
                Some([w, h]) => info.model.resized(w, h),
                None => info.model,
            },
            ego_from_camera,
            phase_ns: phases[phases.len() / 2],
            period_ns: median_gap(&times).unwrap_or(period_ns),
        });
    }
    cameras
}

/// The primary LiDAR's sweep times and the cameras samples pair them with.
struct Timeline<'a> {
    lidar_topic: String,
    sweeps: &'a [Nanos],
    period_ns: Nanos,
    cameras: &'a [Camera],
}

/// The `(sweep, camera)` keys whose messages the mode can find, with the pose track covering
/// the sweep; a note counts the others.
fn sample_keys(
    reader: &LogReader,
    cfg: &SampleConfig,
    tl: &Timeline<'_>,
    covered: impl Fn(Nanos) -> bool,
    notes: &mut Vec<String>,
) -> Vec<(u32, u16)> {
    let period_ns = tl.period_ns;
    let mut keys = Vec::new();
    let mut lost = 0usize;
    let label_sets = reader.labels();
    let mut unlabelled = 0usize;
    for (k, &t_l) in tl.sweeps.iter().enumerate() {
        if !covered(t_l) || !covered(t_l.saturating_sub(period_ns)) {
            lost += tl.cameras.len();
            continue;
        }
        if !label_sets.is_empty() && label_source(label_sets, t_l, period_ns, cfg.labels).is_none()
        {
            unlabelled += 1;
            continue;
        }
        for (c, cam) in tl.cameras.iter().enumerate() {
            let topic = names::camera_image_topic(&cam.name);
            let sync = sync_frame(reader, cam, t_l, period_ns);
            let near =
                |topic: &str, t: Nanos, period: Nanos| closest_within(reader, topic, t, period / 2);
            let ok = match cfg.mode {
                Mode::Synchronized | Mode::Augmented { .. } => sync.is_some(),
                Mode::Stale {
                    camera_s, lidar_s, ..
                } => sync.is_some_and(|s| {
                    (camera_s == 0.0
                        || near(&topic, shift(s.publish_time, -camera_s), cam.period_ns).is_some())
                        && (lidar_s == 0.0
                            || near(&tl.lidar_topic, shift(t_l, -lidar_s), period_ns).is_some())
                }),
                Mode::OnVehicle { budget_s } => reader
                    .latest_arrived(&topic, shift(t_l, budget_s))
                    .is_some(),
            };
            if ok {
                keys.push((k as u32, c as u16));
            } else {
                lost += 1;
            }
        }
    }
    if lost > 0 {
        notes.push(format!(
            "{lost} of {} (sweep, camera) pairs cannot be assembled in mode {} (lost frames, \
             log edges or missing poses)",
            tl.sweeps.len() * tl.cameras.len(),
            cfg.mode.name()
        ));
    }
    if unlabelled > 0 {
        notes.push(format!(
            "{unlabelled} of {} sweeps have no labels with labels = \"{}\" ({} label sets); \
             left out",
            tl.sweeps.len(),
            cfg.labels.name(),
            label_sets.len()
        ));
    }
    keys
}
