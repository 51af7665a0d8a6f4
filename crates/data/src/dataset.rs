//! A dataset over many logs and the assembly of one sample per (log, LiDAR sweep, camera).
//!
//! The dataset keeps, per log, only what it needs to choose messages (sensor names,
//! extrinsics, camera models, the primary LiDAR's sweep times, the ego pose track); the logs
//! themselves are opened on demand through a small LRU of memory-mapped [`LogReader`]s.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::Instant;

use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stalefusion_geom::pose::MAX_EXTRAPOLATION_NS;
use stalefusion_geom::{CameraModel, Nanos, Pose, PoseTrack, secs_between};
use stalefusion_logs::types::{RadarScan, names};
use stalefusion_logs::{IndexEntry, LogError, LogReader};

use crate::config::{Mode, SampleConfig};
use crate::error::{DataError, Result};
use crate::image::decode_jpeg;
use crate::labels::targets_at;
use crate::pillars::bin_points;
use crate::points::{
    CameraAtTc, CameraPoint, Layout, PointSet, PointStats, lidar_input, point_time, project_into,
    radar_input, to_camera,
};
use crate::sample::{Jitter, Sample, SampleKey, SampleMeta, StageTimes, Staleness};

/// How many logs a dataset keeps open by default. An open log costs its index and a few
/// decompressed chunks (a few MB for a 20 s segment), not the file.
pub const DEFAULT_OPEN_READERS: usize = 32;

/// Assumed LiDAR period when a log has a single sweep, ns (10 Hz).
const DEFAULT_PERIOD_NS: Nanos = 100_000_000;

#[derive(Debug, Clone)]
struct Sensor {
    name: String,
    ego_from_sensor: Pose,
}

#[derive(Debug, Clone)]
struct Camera {
    name: String,
    model: CameraModel,
    ego_from_camera: Pose,
    /// Phase lock `T_L - T_C` of this camera's synchronized frames, ns (median over the log).
    phase_ns: Nanos,
}

#[derive(Debug)]
struct LogMeta {
    path: PathBuf,
    /// LiDARs with extrinsics; `lidars[primary]` keys the samples.
    lidars: Vec<Sensor>,
    primary: usize,
    radars: Vec<Sensor>,
    cameras: Vec<Camera>,
    /// `T_L` of every primary sweep, in index order.
    sweeps: Vec<Nanos>,
    /// Median primary sweep period, ns.
    period_ns: Nanos,
    /// `world <- ego`, decoded when the log is first sampled.
    track: OnceLock<Arc<PoseTrack>>,
    labeled: bool,
}

/// An open log: its reader and the radar scans decoded so far. Radar scans are small and
/// every sample reads a second of them, so they are decoded once per open log (a 20 s segment
/// of the default rig holds about 2.5 MB of radar points).
struct OpenLog {
    reader: LogReader,
    /// Per radar (in `LogMeta::radars` order), per scan index: the decoded scan or why not.
    radar: Vec<Vec<ScanSlot>>,
}

/// A radar scan decoded on first use, or why it does not decode.
type ScanSlot = OnceLock<std::result::Result<Arc<RadarScan>, String>>;

impl OpenLog {
    fn new(reader: LogReader, meta: &LogMeta) -> Self {
        let radar = meta
            .radars
            .iter()
            .map(|r| {
                (0..reader.radar_scans(&r.name).len())
                    .map(|_| OnceLock::new())
                    .collect()
            })
            .collect();
        Self { reader, radar }
    }

    /// Scan `index` of radar `radar`, decoded on first use.
    fn radar_scan(
        &self,
        meta: &LogMeta,
        radar: usize,
        index: usize,
    ) -> std::result::Result<Arc<RadarScan>, String> {
        let Some(slot) = self.radar.get(radar).and_then(|v| v.get(index)) else {
            return Err(format!("no radar scan #{index} of radar #{radar}"));
        };
        slot.get_or_init(|| {
            let e = self.reader.radar_scans(&meta.radars[radar].name)[index];
            self.reader
                .radar_scan(&e)
                .map(Arc::new)
                .map_err(|err| err.to_string())
        })
        .clone()
    }
}

/// A bounded LRU of open logs, shared by worker threads.
struct Readers {
    capacity: usize,
    open: Mutex<VecDeque<(u32, Arc<OpenLog>)>>,
    opened: AtomicUsize,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Readers {
    fn get(&self, log: u32, meta: &LogMeta) -> Result<Arc<OpenLog>> {
        {
            let mut open = lock(&self.open);
            if let Some(pos) = open.iter().position(|(i, _)| *i == log)
                && let Some(hit) = open.remove(pos)
            {
                let r = hit.1.clone();
                open.push_front(hit);
                return Ok(r);
            }
        }
        // Open outside the lock: other threads keep using the open logs meanwhile.
        let r = Arc::new(OpenLog::new(LogReader::open(&meta.path)?, meta));
        self.opened.fetch_add(1, Ordering::Relaxed);
        let mut open = lock(&self.open);
        // Another thread may have opened the same log meanwhile: keep one.
        if let Some(pos) = open.iter().position(|(i, _)| *i == log)
            && let Some(hit) = open.remove(pos)
        {
            let r = hit.1.clone();
            open.push_front(hit);
            return Ok(r);
        }
        open.push_front((log, r.clone()));
        open.truncate(self.capacity.max(1));
        Ok(r)
    }
}

/// Samples over many logs: one per (log, primary-LiDAR sweep, camera) that the configured
/// mode can assemble.
pub struct Dataset {
    cfg: SampleConfig,
    logs: Vec<LogMeta>,
    keys: Vec<SampleKey>,
    report: Vec<String>,
    damage: Mutex<Vec<String>>,
    readers: Readers,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("mode", &self.cfg.mode.name())
            .field("logs", &self.logs.len())
            .field("samples", &self.keys.len())
            .finish_non_exhaustive()
    }
}

/// The median difference of sorted times.
fn median_gap(t: &[Nanos]) -> Option<Nanos> {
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
fn newest_at_or_before(entries: &[IndexEntry], t: Nanos) -> Option<IndexEntry> {
    let i = entries.partition_point(|e| e.publish_time <= t);
    let p = entries.get(i.checked_sub(1)?)?.publish_time;
    entries
        .get(entries.partition_point(|e| e.publish_time < p))
        .copied()
}

/// The camera frame phase-locked to the sweep ending at `t_l`: the newest frame captured at or
/// before `t_l`, if it is less than one LiDAR period older (else the frame was lost).
fn sync_frame(frames: &[IndexEntry], t_l: Nanos, period: Nanos) -> Option<IndexEntry> {
    newest_at_or_before(frames, t_l).filter(|e| t_l - e.publish_time < period)
}

/// `t + s` seconds, saturating at the ends of the time range.
fn shift(t: Nanos, s: f64) -> Nanos {
    let v = t as f64 + s * 1e9;
    if v <= 0.0 {
        0
    } else if v >= u64::MAX as f64 {
        u64::MAX
    } else {
        (t as i128 + (s * 1e9).round() as i128).clamp(0, u64::MAX as i128) as Nanos
    }
}

fn closest_within(reader: &LogReader, topic: &str, t: Nanos, tol: Nanos) -> Option<IndexEntry> {
    reader
        .closest(topic, t)
        .filter(|e| e.publish_time.abs_diff(t) <= tol)
}

/// The static extrinsics `ego <- frame` published at the start of `/tf` (capture time 0 or
/// the first pose time), decoding only those messages.
fn static_extrinsics(reader: &LogReader, first_pose: Nanos) -> BTreeMap<String, Pose> {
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
type Scanned = (LogMeta, Vec<(u32, u16)>, Vec<String>);

/// Scans a log; on failure the reason includes the notes gathered before it.
fn scan_log(path: &Path, cfg: &SampleConfig) -> std::result::Result<Scanned, String> {
    let mut notes = Vec::new();
    match scan_log_into(path, cfg, &mut notes) {
        Ok((meta, keys)) => Ok((meta, keys, notes)),
        Err(reason) if notes.is_empty() => Err(reason),
        Err(reason) => Err(format!("{reason} ({})", notes.join("; "))),
    }
}

fn scan_log_into(
    path: &Path,
    cfg: &SampleConfig,
    notes: &mut Vec<String>,
) -> std::result::Result<(LogMeta, Vec<(u32, u16)>), String> {
    let reader = LogReader::open(path).map_err(|e| e.to_string())?;
    notes.extend(reader.damage().iter().map(|d| d.to_string()));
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
    let covered =
        |t: Nanos| t + MAX_EXTRAPOLATION_NS >= first_pose && t <= last_pose + MAX_EXTRAPOLATION_NS;
    let statics = static_extrinsics(&reader, first_pose);
    let extrinsic = |frame: &str| {
        statics
            .get(frame)
            .copied()
            .or_else(|| reader.extrinsic(frame))
    };
    let sensors =
        |list: Vec<String>, frame: fn(&str) -> String, kind: &str, notes: &mut Vec<String>| {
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
        };
    let lidars = sensors(reader.lidars(), names::lidar_frame, "LiDAR", notes);
    if lidars.is_empty() {
        return Err("no LiDAR topic with an extrinsic (samples are made per LiDAR sweep)".into());
    }
    let radars = sensors(reader.radars(), names::radar_frame, "radar", notes);
    if radars.is_empty() {
        notes.push("no radar topic: samples have no radar points".into());
    }
    let primary = reader
        .metadata_named("stalefusion.segment")
        .and_then(|m| m.get("primary_lidar"))
        .and_then(|n| lidars.iter().position(|l| &l.name == n))
        .unwrap_or(0);
    let sweeps: Vec<Nanos> = reader
        .lidar_sweeps(&lidars[primary].name)
        .iter()
        .map(|e| e.publish_time)
        .collect();
    let period_ns = median_gap(&sweeps).unwrap_or(DEFAULT_PERIOD_NS);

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
            .filter_map(|&t_l| sync_frame(frames, t_l, period_ns).map(|e| t_l - e.publish_time))
            .collect();
        if phases.is_empty() {
            notes.push(format!(
                "camera {name}: no frame within one LiDAR period before any sweep end; left out"
            ));
            continue;
        }
        phases.sort_unstable();
        cameras.push(Camera {
            name,
            model: info.model,
            ego_from_camera,
            phase_ns: phases[phases.len() / 2],
        });
    }
    if cameras.is_empty() {
        return Err("no usable camera (calibration, extrinsic and frames)".into());
    }

    let lidar_topic = names::lidar_topic(&lidars[primary].name);
    let mut keys = Vec::new();
    let mut lost = 0usize;
    for (k, &t_l) in sweeps.iter().enumerate() {
        if !covered(t_l) || !covered(t_l.saturating_sub(period_ns)) {
            lost += cameras.len();
            continue;
        }
        for (c, cam) in cameras.iter().enumerate() {
            let frames = reader.camera_frames(&cam.name);
            let topic = names::camera_image_topic(&cam.name);
            let sync = sync_frame(frames, t_l, period_ns);
            let ok = match cfg.mode {
                Mode::Synchronized | Mode::Augmented { .. } => sync.is_some(),
                Mode::Stale {
                    camera_s, lidar_s, ..
                } => {
                    let tol = period_ns / 2;
                    sync.is_some_and(|s| {
                        (camera_s == 0.0
                            || closest_within(
                                &reader,
                                &topic,
                                shift(s.publish_time, -camera_s),
                                tol,
                            )
                            .is_some())
                            && (lidar_s == 0.0
                                || closest_within(&reader, &lidar_topic, shift(t_l, -lidar_s), tol)
                                    .is_some())
                    })
                }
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
            sweeps.len() * cameras.len(),
            cfg.mode.name()
        ));
    }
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

/// What [`Dataset::choose`] picked for a sample.
struct Choice {
    frame: IndexEntry,
    /// `(lidar index, sweep)`.
    lidar: Vec<(usize, IndexEntry)>,
    /// The radar buffer ends at the newest scan captured at or before this time.
    radar_end: Option<Nanos>,
    /// Only scans that had arrived by then count (on-vehicle).
    arrived_by: Option<Nanos>,
    jitter: Option<Jitter>,
    decision: Option<Nanos>,
}

/// A radar buffer: its end `T_R` and the scans in it, `(radar, scan index)`.
struct RadarBuffer {
    t_r: Option<Nanos>,
    scans: Vec<(usize, usize)>,
}

impl Dataset {
    /// Opens a dataset over `paths` (one log per segment). Logs that cannot be read, or that
    /// lack what every sample needs (a LiDAR, a camera with calibration and extrinsic, ego
    /// poses), are left out and listed in [`Dataset::report`]. Fails when no sample is left,
    /// saying why for every log.
    pub fn open<P: AsRef<Path>>(paths: &[P], cfg: SampleConfig) -> Result<Self> {
        cfg.validate().map_err(DataError::Config)?;
        if paths.is_empty() {
            return Err(DataError::EmptyDataset("no logs given".into()));
        }
        let mut logs = Vec::new();
        let mut keys = Vec::new();
        let mut report = Vec::new();
        let mut damage = Vec::new();
        for p in paths {
            let path = p.as_ref();
            match scan_log(path, &cfg) {
                Ok((meta, k, notes)) => {
                    for n in notes {
                        if n.contains("byte offset") {
                            damage.push(n.clone());
                        }
                        report.push(format!("{}: {n}", path.display()));
                    }
                    if k.is_empty() {
                        report.push(format!("{}: no samples", path.display()));
                        continue;
                    }
                    let log = logs.len() as u32;
                    keys.extend(k.into_iter().map(|(sweep, camera)| SampleKey {
                        log,
                        sweep,
                        camera,
                    }));
                    logs.push(meta);
                }
                Err(reason) => report.push(format!("{}: left out: {reason}", path.display())),
            }
        }
        if keys.is_empty() {
            return Err(DataError::EmptyDataset(format!(
                "none of the {} logs yields a sample in mode {}:\n  {}",
                paths.len(),
                cfg.mode.name(),
                report.join("\n  ")
            )));
        }
        Ok(Self {
            cfg,
            logs,
            keys,
            report,
            damage: Mutex::new(damage),
            readers: Readers {
                capacity: DEFAULT_OPEN_READERS,
                open: Mutex::new(VecDeque::new()),
                opened: AtomicUsize::new(0),
            },
        })
    }

    /// Opens a dataset over every `*.mcap` file in `dir` (sorted by name).
    pub fn open_dir(dir: &Path, cfg: SampleConfig) -> Result<Self> {
        let rd = std::fs::read_dir(dir)
            .map_err(|e| DataError::EmptyDataset(format!("cannot list {}: {e}", dir.display())))?;
        let mut paths: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        paths.sort();
        if paths.is_empty() {
            return Err(DataError::EmptyDataset(format!(
                "no .mcap logs in {}",
                dir.display()
            )));
        }
        Self::open(&paths, cfg)
    }

    /// Keeps at most `n` logs open at once (default [`DEFAULT_OPEN_READERS`]).
    pub fn with_open_readers(mut self, n: usize) -> Self {
        self.readers.capacity = n.max(1);
        self
    }

    /// The config samples are assembled with.
    pub fn config(&self) -> &SampleConfig {
        &self.cfg
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether there are no samples (never true for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Every sample key, in dataset order (log, sweep, camera).
    pub fn keys(&self) -> &[SampleKey] {
        &self.keys
    }

    /// The key of sample `index`.
    pub fn key(&self, index: usize) -> Result<SampleKey> {
        self.keys.get(index).copied().ok_or(DataError::OutOfRange {
            index,
            len: self.keys.len(),
        })
    }

    /// The logs that contribute samples, in key order (`SampleKey::log` indexes this).
    pub fn logs(&self) -> Vec<&Path> {
        self.logs.iter().map(|l| l.path.as_path()).collect()
    }

    /// The camera names of log `log` (`SampleKey::camera` indexes this).
    pub fn cameras(&self, log: u32) -> Vec<&str> {
        self.logs
            .get(log as usize)
            .map(|l| l.cameras.iter().map(|c| c.name.as_str()).collect())
            .unwrap_or_default()
    }

    /// Notes from opening: logs left out and why, sensors left out, damage found, pairs that
    /// the mode cannot assemble.
    pub fn report(&self) -> &[String] {
        &self.report
    }

    /// Every damaged record found so far (at open and while assembling samples), each naming
    /// the file and byte offset.
    pub fn damage(&self) -> Vec<String> {
        lock(&self.damage).clone()
    }

    /// How many times a log has been opened (the LRU reopens evicted logs).
    pub fn readers_opened(&self) -> usize {
        self.readers.opened.load(Ordering::Relaxed)
    }

    /// Sample `index` with its random stream seeded by `(seed, epoch, index)`
    /// ([`crate::sample_seed`]): the same sample whatever the order or thread it is made in.
    pub fn sample_at(&self, index: usize, seed: u64, epoch: u64) -> Result<Sample> {
        let key = self.key(index)?;
        let mut rng = ChaCha8Rng::seed_from_u64(crate::loader::sample_seed(seed, epoch, index));
        self.sample(key, &mut rng)
    }

    fn note_damage(&self, reader: &LogReader) {
        let found = reader.damage();
        if found.is_empty() {
            return;
        }
        let mut d = lock(&self.damage);
        for x in found {
            let s = x.to_string();
            if !d.contains(&s) {
                d.push(s);
            }
        }
    }

    fn log_err(&self, reader: &LogReader, e: LogError) -> DataError {
        self.note_damage(reader);
        DataError::Log(e)
    }

    /// The primary sweep closest to `t` and every other LiDAR's sweep closest to it (within
    /// half a period).
    fn lidar_near(
        &self,
        reader: &LogReader,
        meta: &LogMeta,
        primary: Option<IndexEntry>,
        warnings: &mut Vec<String>,
    ) -> Vec<(usize, IndexEntry)> {
        let Some(p) = primary else {
            return Vec::new();
        };
        let mut out = vec![(meta.primary, p)];
        for (i, l) in meta.lidars.iter().enumerate() {
            if i == meta.primary {
                continue;
            }
            let topic = names::lidar_topic(&l.name);
            match closest_within(reader, &topic, p.publish_time, meta.period_ns / 2) {
                Some(e) => out.push((i, e)),
                None => warnings.push(format!(
                    "LiDAR {}: no sweep within half a period of T_L = {} ns; left out",
                    l.name, p.publish_time
                )),
            }
        }
        out
    }

    /// The newest radar scan time at or before `end` over all radars (arrived by `arrived_by`).
    fn newest_radar(
        reader: &LogReader,
        meta: &LogMeta,
        end: Nanos,
        arrived_by: Option<Nanos>,
    ) -> Option<Nanos> {
        meta.radars
            .iter()
            .filter_map(|r| {
                let e = reader.radar_scans(&r.name);
                let i = e.partition_point(|x| x.publish_time <= end);
                e[..i]
                    .iter()
                    .rev()
                    .find(|x| arrived_by.is_none_or(|d| x.log_time <= d))
                    .map(|x| x.publish_time)
            })
            .max()
    }

    /// Chooses the messages of a sample by the configured mode.
    fn choose<R: Rng + ?Sized>(
        &self,
        reader: &LogReader,
        meta: &LogMeta,
        key: SampleKey,
        rng: &mut R,
        warnings: &mut Vec<String>,
    ) -> Result<Choice> {
        let cam = &meta.cameras[key.camera as usize];
        let t_l = meta.sweeps[key.sweep as usize];
        let frames = reader.camera_frames(&cam.name);
        let cam_topic = names::camera_image_topic(&cam.name);
        let primary = &meta.lidars[meta.primary];
        let lidar_topic = names::lidar_topic(&primary.name);
        let key_sweep = reader
            .lidar_sweeps(&primary.name)
            .get(key.sweep as usize)
            .copied();
        let missing = |what: String| DataError::Missing {
            log: meta.path.clone(),
            what,
        };
        let sync = || {
            sync_frame(frames, t_l, meta.period_ns).ok_or_else(|| {
                missing(format!(
                    "camera {}: no frame phase-locked to the sweep at T_L = {t_l} ns",
                    cam.name
                ))
            })
        };
        let radar_sync = Self::newest_radar(reader, meta, t_l, None);
        let mut choice = Choice {
            frame: match frames.first() {
                Some(f) => *f,
                None => return Err(missing(format!("camera {}: no frames", cam.name))),
            },
            lidar: Vec::new(),
            radar_end: radar_sync,
            arrived_by: None,
            jitter: None,
            decision: None,
        };
        match self.cfg.mode {
            Mode::Synchronized => {
                choice.frame = sync()?;
                choice.lidar = self.lidar_near(reader, meta, key_sweep, warnings);
            }
            Mode::Stale {
                camera_s,
                lidar_s,
                radar_s,
            } => {
                let s = sync()?;
                let tol = meta.period_ns / 2;
                choice.frame = if camera_s > 0.0 {
                    let want = shift(s.publish_time, -camera_s);
                    closest_within(reader, &cam_topic, want, tol).ok_or_else(|| {
                        missing(format!("camera {}: no frame near {want} ns", cam.name))
                    })?
                } else {
                    s
                };
                let sweep = if lidar_s > 0.0 {
                    let want = shift(t_l, -lidar_s);
                    let e = closest_within(reader, &lidar_topic, want, tol).ok_or_else(|| {
                        missing(format!("LiDAR {}: no sweep near {want} ns", primary.name))
                    })?;
                    Some(e)
                } else {
                    key_sweep
                };
                choice.lidar = self.lidar_near(reader, meta, sweep, warnings);
                choice.radar_end = radar_sync.map(|t| shift(t, -radar_s));
            }
            Mode::Augmented {
                p_s,
                t_j,
                radar_jitter,
            } => {
                // Always three draws, so the streams after them do not depend on the outcome.
                let stale = rng.random_bool(p_s);
                let dt_c = rng.random_range(-t_j..=t_j);
                let dt_r = rng.random_range(-t_j..=t_j);
                let s = sync()?;
                choice.frame = if stale {
                    reader
                        .closest(&cam_topic, shift(s.publish_time, dt_c))
                        .unwrap_or(s)
                } else {
                    s
                };
                choice.lidar = self.lidar_near(reader, meta, key_sweep, warnings);
                let jitter_radar = stale && radar_jitter;
                if jitter_radar {
                    choice.radar_end = radar_sync.map(|t| shift(t, dt_r));
                }
                choice.jitter = Some(Jitter {
                    stale,
                    camera_s: if stale { dt_c } else { 0.0 },
                    radar_s: jitter_radar.then_some(dt_r),
                });
            }
            Mode::OnVehicle { budget_s } => {
                let d = shift(t_l, budget_s);
                choice.decision = Some(d);
                choice.frame = reader.latest_arrived(&cam_topic, d).ok_or_else(|| {
                    missing(format!(
                        "camera {}: no frame had arrived by {d} ns",
                        cam.name
                    ))
                })?;
                for (i, l) in meta.lidars.iter().enumerate() {
                    match reader.latest_arrived(&names::lidar_topic(&l.name), d) {
                        Some(e) => choice.lidar.push((i, e)),
                        None => warnings.push(format!(
                            "LiDAR {}: no sweep had arrived by the decision time {d} ns",
                            l.name
                        )),
                    }
                }
                // Primary first, as in the other modes.
                choice.lidar.sort_by_key(|(i, _)| *i != meta.primary);
                choice.radar_end = Some(d);
                choice.arrived_by = Some(d);
            }
        }
        Ok(choice)
    }

    /// The radar buffer ending at the newest scan captured at or before `end` (and arrived by
    /// `arrived_by`): the scans with `T_R - L < time <= T_R`, in file order.
    fn radar_buffer(
        &self,
        reader: &LogReader,
        meta: &LogMeta,
        end: Option<Nanos>,
        arrived_by: Option<Nanos>,
    ) -> RadarBuffer {
        let Some(t_r) = end.and_then(|e| Self::newest_radar(reader, meta, e, arrived_by)) else {
            return RadarBuffer {
                t_r: None,
                scans: Vec::new(),
            };
        };
        let lo = t_r.saturating_sub(self.buffer_ns());
        let mut scans: Vec<(usize, usize, IndexEntry)> = Vec::new();
        for (i, r) in meta.radars.iter().enumerate() {
            let e = reader.radar_scans(&r.name);
            let a = e.partition_point(|x| x.publish_time <= lo);
            let b = e.partition_point(|x| x.publish_time <= t_r);
            scans.extend(
                (a..b.max(a))
                    .filter(|&j| arrived_by.is_none_or(|d| e[j].log_time <= d))
                    .map(|j| (i, j, e[j])),
            );
        }
        // File order, so that each chunk is decompressed once.
        scans.sort_by_key(|(i, _, e)| (reader.record_range(e).start, e.publish_time, *i));
        RadarBuffer {
            t_r: Some(t_r),
            scans: scans.into_iter().map(|(i, j, _)| (i, j)).collect(),
        }
    }

    fn buffer_ns(&self) -> Nanos {
        (self.cfg.radar_buffer_s * 1e9).round() as Nanos
    }

    /// Assembles the sample `key`, drawing every random choice (augmentation, pillar
    /// subsampling) from `rng`.
    pub fn sample<R: Rng + ?Sized>(&self, key: SampleKey, rng: &mut R) -> Result<Sample> {
        let start = Instant::now();
        let out_of_range = || DataError::OutOfRange {
            index: usize::MAX,
            len: self.keys.len(),
        };
        let meta = self.logs.get(key.log as usize).ok_or_else(out_of_range)?;
        let cam = meta
            .cameras
            .get(key.camera as usize)
            .ok_or_else(out_of_range)?;
        if key.sweep as usize >= meta.sweeps.len() {
            return Err(out_of_range());
        }
        let cfg = &self.cfg;
        let open = self.readers.get(key.log, meta)?;
        let reader = &open.reader;
        let track = meta
            .track
            .get_or_init(|| Arc::new(reader.ego_track().clone()))
            .as_ref();
        let mut times = StageTimes::default();
        let mut warnings = Vec::new();
        let choice = self.choose(reader, meta, key, rng, &mut warnings)?;

        // Camera.
        let t = Instant::now();
        let frame = reader
            .camera_frame(&choice.frame)
            .map_err(|e| self.log_err(reader, e))?;
        times.read_camera += t.elapsed();
        let t = Instant::now();
        let image_err = |reason: String| DataError::Image {
            log: meta.path.clone(),
            camera: cam.name.clone(),
            t_c: frame.t_c,
            reason,
        };
        let image = decode_jpeg(&frame.jpeg, &cfg.normalize).map_err(image_err)?;
        if (image.width, image.height) != (cam.model.width, cam.model.height) {
            return Err(image_err(format!(
                "decoded {}x{}, the calibration says {}x{}",
                image.width, image.height, cam.model.width, cam.model.height
            )));
        }
        times.jpeg += t.elapsed();
        let t_c = frame.t_c;
        let cam_tc =
            CameraAtTc::new(track, &cam.ego_from_camera, cam.model, t_c).ok_or_else(|| {
                DataError::Missing {
                    log: meta.path.clone(),
                    what: format!("no ego pose at T_C = {t_c} ns"),
                }
            })?;

        // LiDAR: every LiDAR's sweep, merged.
        let mut lidar = PointSet::empty(cfg.lidar_feature_names());
        let mut lidar_stats = PointStats::default();
        let mut staged: Vec<CameraPoint<1>> = Vec::new();
        for &(li, e) in &choice.lidar {
            let t = Instant::now();
            let sweep = reader
                .lidar_sweep(&e)
                .map_err(|err| self.log_err(reader, err))?;
            times.read_lidar += t.elapsed();
            let t = Instant::now();
            staged.clear();
            let ego_from_lidar = &meta.lidars[li].ego_from_sensor;
            to_camera(
                &cam_tc,
                track,
                ego_from_lidar,
                lidar_input(&sweep),
                &mut staged,
                &mut lidar_stats,
            );
            times.transform += t.elapsed();
            let t = Instant::now();
            project_into(
                &cam_tc,
                &staged,
                Layout::Lidar,
                cfg.dt_feature,
                &mut lidar,
                &mut lidar_stats,
            );
            times.projection += t.elapsed();
        }
        if choice.lidar.is_empty() {
            warnings.push("no LiDAR sweep: LiDAR points empty".into());
        }

        // Radar: the buffer of all radars, merged.
        let mut radar = PointSet::empty(cfg.radar_feature_names());
        let mut radar_stats = PointStats::default();
        let buffer = self.radar_buffer(reader, meta, choice.radar_end, choice.arrived_by);
        if meta.radars.is_empty() {
            warnings.push("no radar topic in the log: radar points empty".into());
        } else if buffer.t_r.is_none() {
            warnings.push("no radar scan before the buffer end: radar points empty".into());
        }
        if let Some(t_r) = buffer.t_r {
            let lo = t_r.saturating_sub(self.buffer_ns());
            let mut staged: Vec<CameraPoint<4>> = Vec::new();
            let mut damaged = 0usize;
            for &(ri, j) in &buffer.scans {
                let t = Instant::now();
                let scan = match open.radar_scan(meta, ri, j) {
                    Ok(s) => s,
                    Err(err) => {
                        damaged += 1;
                        if damaged == 1 {
                            warnings.push(format!("radar scan skipped: {err}"));
                        }
                        self.note_damage(reader);
                        continue;
                    }
                };
                times.read_radar += t.elapsed();
                let t = Instant::now();
                let input = scan.points.iter().filter_map(|p| {
                    let t_i = point_time(scan.t_r, p.t);
                    // Outside the buffer window: not part of this sample (not counted).
                    if t_i.is_some_and(|ti| ti <= lo || ti > t_r) {
                        return None;
                    }
                    Some(radar_input(scan.t_r, p))
                });
                to_camera(
                    &cam_tc,
                    track,
                    &meta.radars[ri].ego_from_sensor,
                    input,
                    &mut staged,
                    &mut radar_stats,
                );
                times.transform += t.elapsed();
            }
            if damaged > 1 {
                warnings.push(format!("{damaged} damaged radar scans skipped in all"));
            }
            let t = Instant::now();
            project_into(
                &cam_tc,
                &staged,
                Layout::Radar,
                cfg.dt_feature,
                &mut radar,
                &mut radar_stats,
            );
            times.projection += t.elapsed();
        }
        for (name, s) in [("LiDAR", &lidar_stats), ("radar", &radar_stats)] {
            if s.non_finite > 0 {
                warnings.push(format!(
                    "{name}: {} points with non-finite values dropped",
                    s.non_finite
                ));
            }
            if s.no_pose > 0 {
                warnings.push(format!(
                    "{name}: {} points outside the ego pose track dropped",
                    s.no_pose
                ));
            }
        }

        // Labels at T_C.
        let mut targets = Vec::new();
        let mut label_time = None;
        if meta.labeled {
            let t = Instant::now();
            let labels = reader
                .labels_closest(t_l_of(meta, key))
                .map_err(|e| self.log_err(reader, e))?;
            times.read_labels += t.elapsed();
            let t = Instant::now();
            if let Some(labels) = labels {
                label_time = Some(labels.t);
                targets = targets_at(&labels, &cam_tc, &cfg.ignore, &[&lidar, &radar]);
            }
            times.labels += t.elapsed();
        }

        // Pillars.
        let t = Instant::now();
        let (w, h) = (cam.model.width, cam.model.height);
        let lidar_pillars = bin_points(&lidar, w, h, cfg.stride, cfg.lidar_points_per_pillar, rng);
        let radar_pillars = bin_points(&radar, w, h, cfg.stride, cfg.radar_points_per_pillar, rng);
        times.pillars += t.elapsed();

        // Staleness against the newest synchronized pairing the sample uses.
        let lidar_t_l = choice.lidar.first().map(|(_, e)| e.publish_time);
        let t_ref = t_l_of(meta, key)
            .max(lidar_t_l.unwrap_or(0))
            .max(t_c.saturating_add(cam.phase_ns));
        let t_c_on_time = t_ref.saturating_sub(cam.phase_ns);
        let radar_on_time = Self::newest_radar(reader, meta, t_ref, None);
        let staleness = Staleness {
            camera_s: secs_between(t_c_on_time, t_c),
            lidar_s: lidar_t_l.map(|x| secs_between(t_ref, x)),
            radar_s: match (radar_on_time, buffer.t_r) {
                (Some(on), Some(used)) => Some(secs_between(on, used)),
                _ => None,
            },
        };
        times.total = start.elapsed();
        Ok(Sample {
            key,
            meta: SampleMeta {
                log: meta.path.clone(),
                camera: cam.name.clone(),
                mode: cfg.mode.name(),
                t_l: t_l_of(meta, key),
                t_c,
                t_c_on_time,
                lidar_t_l,
                t_r: buffer.t_r,
                label_time,
                decision_time: choice.decision,
                staleness,
                jitter: choice.jitter,
            },
            camera: cam.model,
            image,
            lidar,
            radar,
            lidar_stats,
            radar_stats,
            lidar_pillars,
            radar_pillars,
            targets,
            labeled: meta.labeled,
            warnings,
            times,
        })
    }
}

fn t_l_of(meta: &LogMeta, key: SampleKey) -> Nanos {
    meta.sweeps[key.sweep as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_saturates_and_rounds() {
        assert_eq!(shift(1_000_000_000, -0.1), 900_000_000);
        assert_eq!(shift(5, -1.0), 0);
        assert_eq!(shift(100, 0.000_000_01), 110);
    }

    #[test]
    fn median_gap_ignores_duplicates() {
        assert_eq!(median_gap(&[0, 100, 100, 200, 300]), Some(100));
        assert_eq!(median_gap(&[5]), None);
    }
}
