//! Assembling one sample: choosing the camera frame, sweeps and radar buffer by mode, then
//! decoding, motion compensation, projection, labels and pillars.

use std::time::Instant;

use rand::{Rng, RngExt};
use stalefusion_geom::{Nanos, PoseTrack, secs_between};
use stalefusion_logs::IndexEntry;
use stalefusion_logs::LogReader;
use stalefusion_logs::types::names;
use std::sync::Arc;

use super::Dataset;
use super::open_log::OpenLog;
use super::scan::{LabelSource, LogMeta, closest_within, label_source, shift, sync_frame};
use crate::config::{Mode, Reference};
use crate::error::{DataError, Result};
use crate::image::{ImageArray, decode_jpeg_resized};
use crate::labels::{Evidence, Target, interpolate_labels, targets_at};
use crate::pillars::bin_points;
use crate::points::{
    CameraAtTc, CameraPoint, Layout, PointSet, PointStats, lidar_input, point_time, project_into,
    radar_input, to_camera,
};
use crate::sample::{Jitter, Sample, SampleKey, SampleMeta, StageTimes, Staleness};

/// What [`Dataset::choose`] picked for a sample.
pub(super) struct Choice {
    pub(super) frame: IndexEntry,
    /// The on-time camera time `T_C` of the key's cycle: the phase-locked frame's capture
    /// time, or `T_L` less the camera's phase where the log has no such frame.
    pub(super) on_time: Nanos,
    /// `(lidar index, sweep)`.
    pub(super) lidar: Vec<(usize, IndexEntry)>,
    /// The radar buffer ends at the newest scan captured at or before this time.
    pub(super) radar_end: Option<Nanos>,
    /// Only scans that had arrived by then count (on-vehicle).
    pub(super) arrived_by: Option<Nanos>,
    pub(super) jitter: Option<Jitter>,
    pub(super) decision: Option<Nanos>,
}

/// A radar buffer: its end `T_R` and the scans in it, `(radar, scan index)`.
pub(super) struct RadarBuffer {
    pub(super) t_r: Option<Nanos>,
    pub(super) scans: Vec<(usize, usize)>,
}

impl Dataset {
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
        let key_sweep = reader
            .lidar_sweeps(&meta.lidars[meta.primary].name)
            .get(key.sweep as usize)
            .copied();
        let sync_entry = sync_frame(reader, cam, t_l, meta.period_ns);
        let sync = || {
            sync_entry.ok_or_else(|| {
                missing(
                    meta,
                    format!(
                        "camera {}: no frame phase-locked to the sweep at T_L = {t_l} ns",
                        cam.name
                    ),
                )
            })
        };
        let radar_sync = Self::newest_radar(reader, meta, t_l, None);
        let on_time = sync_entry.map_or(t_l.saturating_sub(cam.phase_ns), |e| e.publish_time);
        let mut choice = Choice {
            on_time,
            frame: match frames.first() {
                Some(f) => *f,
                None => return Err(missing(meta, format!("camera {}: no frames", cam.name))),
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
                let (frame, sweep) =
                    stale_pair(reader, meta, key, sync()?, key_sweep, camera_s, lidar_s)?;
                choice.frame = frame;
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
                on_vehicle(reader, meta, key, budget_s, &mut choice, warnings)?;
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
    /// subsampling) from `rng`. The stages, in order: choose the messages by mode, read and
    /// decode the camera frame, merge the LiDAR sweeps, merge the radar buffer, place the
    /// labels, bin the pillars, measure the staleness.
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
        let (image, cam_tc) = self.camera_stage(reader, meta, key, &choice, track, &mut times)?;
        let (t_c, t_ref) = (cam_tc.t_frame, cam_tc.t_c);
        let at = At {
            meta,
            open: &open,
            track,
            cam_tc: &cam_tc,
        };
        let (lidar, lidar_stats) = self.lidar_points(&at, &choice, &mut times, &mut warnings)?;
        let buffer = self.radar_buffer(reader, meta, choice.radar_end, choice.arrived_by);
        let (radar, radar_stats) = self.radar_points(&at, &buffer, &mut times, &mut warnings);
        for (name, s) in [("LiDAR", &lidar_stats), ("radar", &radar_stats)] {
            dropped_point_warnings(name, s, &mut warnings);
        }
        let (targets, label_time) = self.labels(&at, key, [&lidar, &radar], &mut times)?;

        let t = Instant::now();
        let (w, h) = (cam.model.width, cam.model.height);
        let lidar_pillars = bin_points(&lidar, w, h, cfg.stride, cfg.lidar_points_per_pillar, rng);
        let radar_pillars = bin_points(&radar, w, h, cfg.stride, cfg.radar_points_per_pillar, rng);
        times.pillars += t.elapsed();

        let lidar_t_l = choice.lidar.first().map(|(_, e)| e.publish_time);
        let (staleness, t_c_on_time) = staleness(
            reader,
            meta,
            key,
            [t_c, choice.on_time],
            lidar_t_l,
            buffer.t_r,
        );
        times.total = start.elapsed();
        Ok(Sample {
            key,
            meta: SampleMeta {
                log: meta.path.clone(),
                camera: cam.name.clone(),
                mode: cfg.mode.name(),
                t_l: t_l_of(meta, key),
                t_c,
                t_ref,
                reference: cfg.reference,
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

    /// Reads and decodes the chosen frame, and places the camera where points and labels go
    /// (docs/data.md, "Reference convention"): at the on-time `T_C` or at the frame's own
    /// capture time. `dt` is always against the frame's capture time (`t_frame`).
    fn camera_stage(
        &self,
        reader: &LogReader,
        meta: &LogMeta,
        key: SampleKey,
        choice: &Choice,
        track: &PoseTrack,
        times: &mut StageTimes,
    ) -> Result<(ImageArray, CameraAtTc)> {
        let cam = &meta.cameras[key.camera as usize];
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
        let size = self
            .cfg
            .image_size
            .map(|_| (cam.model.width, cam.model.height));
        let image =
            decode_jpeg_resized(&frame.jpeg, &self.cfg.normalize, size).map_err(image_err)?;
        if (image.width, image.height) != (cam.model.width, cam.model.height) {
            return Err(image_err(format!(
                "decoded {}x{}, the calibration says {}x{}",
                image.width, image.height, cam.model.width, cam.model.height
            )));
        }
        times.jpeg += t.elapsed();
        let t_ref = match self.cfg.reference {
            Reference::OnTime => choice.on_time,
            Reference::Capture => frame.t_c,
        };
        let cam_tc = CameraAtTc::new(track, &cam.ego_from_camera, cam.model, t_ref)
            .ok_or_else(|| DataError::Missing {
                log: meta.path.clone(),
                what: format!("no ego pose at T_C = {t_ref} ns"),
            })?
            .with_frame_time(frame.t_c);
        Ok((image, cam_tc))
    }

    /// Every chosen LiDAR sweep, compensated to the camera's `T_C` and projected, merged.
    fn lidar_points(
        &self,
        at: &At<'_>,
        choice: &Choice,
        times: &mut StageTimes,
        warnings: &mut Vec<String>,
    ) -> Result<(PointSet, PointStats)> {
        let reader = &at.open.reader;
        let mut lidar = PointSet::empty(self.cfg.lidar_feature_names());
        let mut stats = PointStats::default();
        let mut staged: Vec<CameraPoint<1>> = Vec::new();
        for &(li, e) in &choice.lidar {
            let t = Instant::now();
            let sweep = reader
                .lidar_sweep(&e)
                .map_err(|err| self.log_err(reader, err))?;
            times.read_lidar += t.elapsed();
            let t = Instant::now();
            staged.clear();
            let ego_from_lidar = &at.meta.lidars[li].ego_from_sensor;
            to_camera(
                at.cam_tc,
                at.track,
                ego_from_lidar,
                lidar_input(&sweep),
                &mut staged,
                &mut stats,
            );
            times.transform += t.elapsed();
            let t = Instant::now();
            project_into(
                at.cam_tc,
                &staged,
                Layout::Lidar,
                self.cfg.dt_feature,
                &mut lidar,
                &mut stats,
            );
            times.projection += t.elapsed();
        }
        if choice.lidar.is_empty() {
            warnings.push("no LiDAR sweep: LiDAR points empty".into());
        }
        Ok((lidar, stats))
    }

    /// The radar buffer of all radars, compensated to the camera's `T_C` and projected,
    /// merged. A damaged scan is skipped with a warning; the rest of the buffer is kept.
    fn radar_points(
        &self,
        at: &At<'_>,
        buffer: &RadarBuffer,
        times: &mut StageTimes,
        warnings: &mut Vec<String>,
    ) -> (PointSet, PointStats) {
        let mut radar = PointSet::empty(self.cfg.radar_feature_names());
        let mut stats = PointStats::default();
        if at.meta.radars.is_empty() {
            warnings.push("no radar topic in the log: radar points empty".into());
        } else if buffer.t_r.is_none() {
            warnings.push("no radar scan before the buffer end: radar points empty".into());
        }
        let Some(t_r) = buffer.t_r else {
            return (radar, stats);
        };
        let lo = t_r.saturating_sub(self.buffer_ns());
        let mut staged: Vec<CameraPoint<4>> = Vec::new();
        let mut damaged = 0usize;
        for &(ri, j) in &buffer.scans {
            let t = Instant::now();
            let scan = match at.open.radar_scan(at.meta, ri, j) {
                Ok(s) => s,
                Err(err) => {
                    damaged += 1;
                    if damaged == 1 {
                        warnings.push(format!("radar scan skipped: {err}"));
                    }
                    self.note_damage(&at.open.reader);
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
                at.cam_tc,
                at.track,
                &at.meta.radars[ri].ego_from_sensor,
                input,
                &mut staged,
                &mut stats,
            );
            times.transform += t.elapsed();
        }
        if damaged > 1 {
            warnings.push(format!("{damaged} damaged radar scans skipped in all"));
        }
        let t = Instant::now();
        project_into(
            at.cam_tc,
            &staged,
            Layout::Radar,
            self.cfg.dt_feature,
            &mut radar,
            &mut stats,
        );
        times.projection += t.elapsed();
        (radar, stats)
    }

    /// The key sweep's label set placed at the camera's `T_C`, with the evidence rule counted
    /// on the sample's `[lidar, radar]` points; and the label set's time.
    fn labels(
        &self,
        at: &At<'_>,
        key: SampleKey,
        [lidar, radar]: [&PointSet; 2],
        times: &mut StageTimes,
    ) -> Result<(Vec<Target>, Option<Nanos>)> {
        if !at.meta.labeled {
            return Ok((Vec::new(), None));
        }
        let reader = &at.open.reader;
        let t = Instant::now();
        let t_l = t_l_of(at.meta, key);
        let sets = reader.labels();
        let read = |i: usize| reader.label_set(&sets[i]);
        let labels = match label_source(sets, t_l, at.meta.period_ns, self.cfg.labels) {
            Some(LabelSource::Keyframe(i)) => read(i).map(Some),
            Some(LabelSource::Between(b, a)) => {
                read(b).and_then(|b| read(a).map(|a| Some(interpolate_labels(&b, &a, t_l))))
            }
            None => Ok(None),
        }
        .map_err(|e| self.log_err(reader, e))?;
        times.read_labels += t.elapsed();
        let Some(labels) = labels else {
            return Ok((Vec::new(), None));
        };
        let t = Instant::now();
        let evidence = Evidence {
            lidar: Some(lidar),
            radar: Some(radar),
        };
        let targets = targets_at(&labels, at.cam_tc, &self.cfg.ignore, evidence);
        times.labels += t.elapsed();
        Ok((targets, Some(labels.t)))
    }
}

/// What the point and label stages of one sample share: the log, its ego track and the camera
/// the geometry is placed in.
struct At<'a> {
    meta: &'a LogMeta,
    open: &'a OpenLog,
    track: &'a PoseTrack,
    cam_tc: &'a CameraAtTc,
}

/// Warnings for the points a stage dropped (non-finite values, outside the pose track).
fn dropped_point_warnings(name: &str, s: &PointStats, warnings: &mut Vec<String>) {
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

/// Staleness against the newest synchronized pairing the sample uses (paper eq. 1), and that
/// pairing's on-time camera time: the key's phase-locked frame (`on_time`) when the key's sweep
/// is the newest, else the newest `T_L` less the camera's phase.
fn staleness(
    reader: &LogReader,
    meta: &LogMeta,
    key: SampleKey,
    [t_c, on_time]: [Nanos; 2],
    lidar_t_l: Option<Nanos>,
    t_r: Option<Nanos>,
) -> (Staleness, Nanos) {
    let cam = &meta.cameras[key.camera as usize];
    let t_key = t_l_of(meta, key);
    let t_newest = t_key
        .max(lidar_t_l.unwrap_or(0))
        .max(t_c.saturating_add(cam.phase_ns));
    // A camera that runs free between triggers (nuScenes' 12 Hz) is off its phase by up to half
    // a LiDAR period; its nearest frame is still the on-time one.
    let t_c_on_time = if t_newest == t_key {
        on_time
    } else {
        t_newest.saturating_sub(cam.phase_ns)
    };
    let radar_on_time = Dataset::newest_radar(reader, meta, t_newest, None);
    let staleness = Staleness {
        camera_s: secs_between(t_c_on_time, t_c),
        lidar_s: lidar_t_l.map(|x| secs_between(t_newest, x)),
        radar_s: match (radar_on_time, t_r) {
            (Some(on), Some(used)) => Some(secs_between(on, used)),
            _ => None,
        },
    };
    (staleness, t_c_on_time)
}

/// The error for a message the mode needs and the log lacks.
fn missing(meta: &LogMeta, what: String) -> DataError {
    DataError::Missing {
        log: meta.path.clone(),
        what,
    }
}

/// A stale mode's camera frame and primary sweep: the ones closest to the synchronized pair
/// moved back by the mode's staleness (within half that sensor's own period), or the
/// synchronized ones where a modality is not stale.
fn stale_pair(
    reader: &LogReader,
    meta: &LogMeta,
    key: SampleKey,
    sync: IndexEntry,
    key_sweep: Option<IndexEntry>,
    camera_s: f64,
    lidar_s: f64,
) -> Result<(IndexEntry, Option<IndexEntry>)> {
    let cam = &meta.cameras[key.camera as usize];
    let primary = &meta.lidars[meta.primary];
    let frame = if camera_s != 0.0 {
        let want = shift(sync.publish_time, -camera_s);
        let topic = names::camera_image_topic(&cam.name);
        closest_within(reader, &topic, want, cam.period_ns / 2).ok_or_else(|| {
            missing(
                meta,
                format!("camera {}: no frame near {want} ns", cam.name),
            )
        })?
    } else {
        sync
    };
    let sweep = if lidar_s != 0.0 {
        let want = shift(t_l_of(meta, key), -lidar_s);
        let topic = names::lidar_topic(&primary.name);
        let e = closest_within(reader, &topic, want, meta.period_ns / 2).ok_or_else(|| {
            missing(
                meta,
                format!("LiDAR {}: no sweep near {want} ns", primary.name),
            )
        })?;
        Some(e)
    } else {
        key_sweep
    };
    Ok((frame, sweep))
}

/// The on-vehicle choice at the decision time `T_L + budget`, cycle by cycle: this sweep's
/// data if it has arrived, older (stale) data if not, never the next cycle's (the camera
/// frames of a cycle precede its `T_L`).
fn on_vehicle(
    reader: &LogReader,
    meta: &LogMeta,
    key: SampleKey,
    budget_s: f64,
    choice: &mut Choice,
    warnings: &mut Vec<String>,
) -> Result<()> {
    let cam = &meta.cameras[key.camera as usize];
    let t_l = t_l_of(meta, key);
    let d = shift(t_l, budget_s);
    choice.decision = Some(d);
    let cam_topic = names::camera_image_topic(&cam.name);
    choice.frame = reader
        .latest_arrived_captured_by(&cam_topic, d, t_l)
        .ok_or_else(|| {
            missing(
                meta,
                format!("camera {}: no frame had arrived by {d} ns", cam.name),
            )
        })?;
    for (i, l) in meta.lidars.iter().enumerate() {
        match reader.latest_arrived_captured_by(&names::lidar_topic(&l.name), d, t_l) {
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
    Ok(())
}

pub(super) fn t_l_of(meta: &LogMeta, key: SampleKey) -> Nanos {
    meta.sweeps[key.sweep as usize]
}
