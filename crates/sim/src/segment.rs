//! Simulating one segment: the sensor timeline (LiDAR sweeps, phase-locked camera frames,
//! free-running radar scans, 100 Hz ego poses, labels), the latency model, and the log.
//!
//! Timeline rules (DESIGN.md, paper §2.1): LiDAR sweep `k` ends at `T_L = t_start + (k+1)/f`;
//! camera `c` captures frame `k` at `T_C = T_L - (θ_L - θ_C mod 2π)/(2π f)` where θ_L is the
//! first LiDAR's sweep-end azimuth and θ_C the camera heading (both in the ego frame); radar `r`
//! fires at `t_start + offset_r + j/f_r`. Each message arrives at capture + a delay drawn from
//! the latency model (or never, if dropped); the log is written in arrival order.
//!
//! Determinism: every random draw comes from a generator seeded by (segment seed, stream,
//! sensor, event), so the output does not depend on thread count or scheduling.

use crate::config::SimConfig;
use crate::latency::Modality;
use crate::scene::World;
use crate::sensors;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use stalefusion_config::seed::splitmix64;
use stalefusion_geom::{Nanos, Pose, to_nanos};
use stalefusion_logs::types::{Label, LabelSet, Message, Transform, names};
use stalefusion_logs::{LogError, LogWriter};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Time of the first sensor capture in every segment, ns. Earlier times leave room for a full
/// radar buffer and pose history before it.
pub const T_START: Nanos = 1_000_000_000;

/// Ego poses are published from this long before the first capture, ns.
const POSE_LEAD: Nanos = 1_000_000_000;

/// The period of ego poses on `/tf` (100 Hz), ns.
pub const POSE_PERIOD: Nanos = 10_000_000;

/// Sensor events are computed in windows of this much capture time, then flushed in arrival
/// order; bounds memory to about one window of data plus the maximum delay.
const WINDOW: Nanos = 1_000_000_000;

/// What went wrong while simulating.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The world could not be generated from the config.
    #[error("world: {0}")]
    World(#[from] crate::world::WorldError),
    /// A sensor config is invalid.
    #[error("sensor: {0}")]
    Sensor(String),
    /// Writing the log failed.
    #[error(transparent)]
    Log(#[from] LogError),
    /// File system error.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// What one simulated segment produced.
#[derive(Debug, Clone)]
pub struct SegmentReport {
    /// The log file.
    pub path: PathBuf,
    /// Seconds of sensor data.
    pub duration_s: f64,
    /// Messages written (after drops).
    pub messages: usize,
    /// Messages lost by the latency model.
    pub dropped: usize,
    /// Size of the log, bytes.
    pub bytes: u64,
}

/// The seed of segment `index` of a dataset with master seed `seed`.
pub fn segment_seed(seed: u64, index: usize) -> u64 {
    splitmix64(seed ^ splitmix64(index as u64 + 0x5EED))
}

/// Random streams, one per purpose, so adding draws to one never shifts another.
#[derive(Clone, Copy)]
enum Stream {
    Lidar = 1,
    Camera = 2,
    Radar = 3,
    Delay = 4,
}

fn rng_for(seed: u64, stream: Stream, sensor: usize, event: usize) -> ChaCha8Rng {
    let s = splitmix64(
        seed ^ splitmix64(((stream as u64) << 56) ^ ((sensor as u64) << 40) ^ event as u64),
    );
    ChaCha8Rng::seed_from_u64(s)
}

/// One sensor capture to simulate.
#[derive(Debug, Clone, Copy)]
enum Event {
    Lidar { sensor: usize, k: usize, t_l: Nanos },
    Camera { sensor: usize, k: usize, t_c: Nanos },
    Radar { sensor: usize, j: usize, t_r: Nanos },
    Pose { k: usize, t: Nanos },
    Labels { t: Nanos },
}

impl Event {
    fn time(&self) -> Nanos {
        match *self {
            Event::Lidar { t_l, .. } => t_l,
            Event::Camera { t_c, .. } => t_c,
            Event::Radar { t_r, .. } => t_r,
            Event::Pose { t, .. } | Event::Labels { t } => t,
        }
    }
}

struct Pending {
    log_time: Nanos,
    capture: Nanos,
    order: u64,
    message: Message,
}

/// The full list of capture events of a segment, in capture order.
fn timeline(cfg: &SimConfig) -> Vec<Event> {
    let rig = &cfg.rig;
    let t_end = T_START + to_nanos(cfg.duration_s);
    let mut events = Vec::new();
    let lidar0 = &rig.lidars[0];
    let f = lidar0.rate_hz;
    let period = 1.0 / f;
    let theta_l = lidar0.sweep_end_azimuth_ego();
    let mut k = 0usize;
    loop {
        let t_l = T_START + to_nanos((k + 1) as f64 * period);
        if t_l > t_end {
            break;
        }
        for sensor in 0..rig.lidars.len() {
            events.push(Event::Lidar { sensor, k, t_l });
        }
        for (sensor, cam) in rig.cameras.iter().enumerate() {
            let dtheta = (theta_l - cam.heading_ego()).rem_euclid(std::f64::consts::TAU);
            let offset = to_nanos(period * dtheta / std::f64::consts::TAU);
            events.push(Event::Camera {
                sensor,
                k,
                t_c: t_l - offset,
            });
        }
        events.push(Event::Labels { t: t_l });
        k += 1;
    }
    for (sensor, radar) in rig.radars.iter().enumerate() {
        let mut j = 0usize;
        loop {
            let t_r = T_START + to_nanos(radar.firing_offset_s + j as f64 / radar.rate_hz);
            if t_r > t_end {
                break;
            }
            events.push(Event::Radar { sensor, j, t_r });
            j += 1;
        }
    }
    let mut k = 0usize;
    let mut t = T_START - POSE_LEAD;
    while t <= t_end + POSE_PERIOD * 20 {
        events.push(Event::Pose { k, t });
        k += 1;
        t += POSE_PERIOD;
    }
    events.sort_by_key(|e| e.time());
    events
}

/// Simulates one event into a message with its arrival time (`None` if dropped).
fn simulate_event(
    world: &World,
    cfg: &SimConfig,
    seed: u64,
    index: usize,
    event: Event,
) -> Option<Pending> {
    let rig = &cfg.rig;
    let (message, modality, sensor, n) = match event {
        Event::Lidar { sensor, k, t_l } => {
            let lc = &rig.lidars[sensor];
            let mut rng = rng_for(seed, Stream::Lidar, sensor, k);
            let sweep = sensors::simulate_sweep(world, lc, &lc.mount.pose(), t_l, &mut rng);
            (Message::Lidar(sweep), Some(Modality::Lidar), sensor, k)
        }
        Event::Camera { sensor, k, t_c } => {
            let cc = &rig.cameras[sensor];
            let mut rng = rng_for(seed, Stream::Camera, sensor, k);
            let rendered = sensors::render_frame(world, cc, &cc.mount.camera_pose(), t_c, &mut rng);
            (
                Message::Camera(rendered.frame),
                Some(Modality::Camera),
                100 + sensor,
                k,
            )
        }
        Event::Radar { sensor, j, t_r } => {
            let rc = &rig.radars[sensor];
            let mut rng = rng_for(seed, Stream::Radar, sensor, j);
            let scan = sensors::simulate_scan(world, rc, &rc.mount.pose(), t_r, &mut rng);
            (Message::Radar(scan), Some(Modality::Radar), 200 + sensor, j)
        }
        Event::Pose { k, t } => {
            let pose = world.ego_pose(t);
            let tf = Transform {
                t,
                parent: names::WORLD.into(),
                child: names::EGO.into(),
                pose,
            };
            (Message::Transform(tf), Some(Modality::Pose), 300, k)
        }
        Event::Labels { t } => (
            Message::Labels(labels_at(world, t, cfg.label_range_m)),
            None,
            400,
            index,
        ),
    };
    let capture = event.time();
    // Labels are offline truth: they "arrive" when captured.
    let delay = match modality {
        Some(m) => cfg
            .latency
            .model(m)
            .sample(&mut rng_for(seed, Stream::Delay, sensor, n))?,
        None => 0,
    };
    Some(Pending {
        log_time: capture + delay,
        capture,
        order: ((sensor as u64) << 32) | n as u64,
        message,
    })
}

/// Ground truth at `t`: every agent within `range` metres of the ego.
pub fn labels_at(world: &World, t: Nanos, range: f64) -> LabelSet {
    let ego = world.ego_pose(t).translation.vector;
    let objects = world
        .agents()
        .filter_map(|(i, track_id, class)| {
            let box3 = world.objects[i].label_box(t);
            let d = (box3.center.coords - ego).xy().norm();
            (d <= range).then_some(Label {
                track_id,
                class,
                box3,
            })
        })
        .collect();
    LabelSet { t, objects }
}

/// Writes the static records: extrinsics, camera calibrations, rig and segment metadata.
fn write_static(
    writer: &mut LogWriter,
    cfg: &SimConfig,
    seed: u64,
    index: usize,
) -> Result<(), SimError> {
    let t0 = T_START - POSE_LEAD;
    let rig = &cfg.rig;
    let mut statics: Vec<(String, Pose)> = Vec::new();
    statics.extend(
        rig.lidars
            .iter()
            .map(|l| (names::lidar_frame(&l.name), l.mount.pose())),
    );
    statics.extend(
        rig.cameras
            .iter()
            .map(|c| (names::camera_frame(&c.name), c.mount.camera_pose())),
    );
    statics.extend(
        rig.radars
            .iter()
            .map(|r| (names::radar_frame(&r.name), r.mount.pose())),
    );
    let cameras: Vec<_> = rig
        .cameras
        .iter()
        .map(|c| (c.name.clone(), c.model()))
        .collect();
    writer.write_rig(&statics, &cameras, t0)?;
    let mut meta = BTreeMap::new();
    meta.insert("seed".to_string(), seed.to_string());
    meta.insert("dataset_seed".to_string(), cfg.seed.to_string());
    meta.insert("index".to_string(), index.to_string());
    meta.insert("duration_s".to_string(), cfg.duration_s.to_string());
    meta.insert("t_start_ns".to_string(), T_START.to_string());
    meta.insert(
        "latency_profile".to_string(),
        format!("{:?}", cfg.latency.profile).to_lowercase(),
    );
    meta.insert("primary_lidar".to_string(), rig.lidars[0].name.clone());
    meta.insert(
        "config_toml".to_string(),
        toml::to_string(cfg).unwrap_or_else(|e| format!("<unserializable: {e}>")),
    );
    writer.write_metadata("stalefusion.segment", &meta)?;
    Ok(())
}

/// Simulates segment `index` of the dataset described by `cfg` into the log `path`.
/// `progress` is called with the fraction done (0..1).
pub fn simulate_segment(
    cfg: &SimConfig,
    index: usize,
    path: &Path,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<SegmentReport, SimError> {
    cfg.validate().map_err(SimError::Sensor)?;
    let seed = segment_seed(cfg.seed, index);
    let world = crate::world::generate(&cfg.world, seed, 0, cfg.duration_s + 3.0)?;
    let events = timeline(cfg);
    let mut writer = LogWriter::create(path)?;
    write_static(&mut writer, cfg, seed, index)?;

    let (mut messages, mut dropped) = (0usize, 0usize);
    let mut pending: Vec<Pending> = Vec::new();
    let t_first = events.first().map_or(0, |e| e.time());
    let t_last = events.last().map_or(0, |e| e.time());
    let mut start = 0usize;
    let mut window_end = t_first + WINDOW;
    while start < events.len() {
        let end = events[start..].partition_point(|e| e.time() < window_end) + start;
        let batch: Vec<Option<Pending>> = events[start..end]
            .par_iter()
            .map(|&e| simulate_event(&world, cfg, seed, index, e))
            .collect();
        for p in batch {
            match p {
                Some(p) => pending.push(p),
                None => dropped += 1,
            }
        }
        // Any later message is captured at or after window_end, so it arrives no earlier.
        pending.sort_by_key(|p| (p.log_time, p.capture, p.order));
        let ready = pending.partition_point(|p| p.log_time < window_end);
        for p in pending.drain(..ready) {
            writer.write(&p.message, p.log_time)?;
            messages += 1;
        }
        start = end;
        window_end += WINDOW;
        progress(((window_end - t_first) as f64 / (t_last - t_first + 1) as f64).min(1.0));
    }
    for p in pending.drain(..) {
        writer.write(&p.message, p.log_time)?;
        messages += 1;
    }
    writer.finish()?;
    let bytes = std::fs::metadata(path)
        .map_err(|source| SimError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .len();
    progress(1.0);
    Ok(SegmentReport {
        path: path.to_path_buf(),
        duration_s: cfg.duration_s,
        messages,
        dropped,
        bytes,
    })
}

/// The file name of segment `index`.
pub fn segment_file_name(index: usize) -> String {
    format!("segment_{index:04}.mcap")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_are_phase_locked_to_the_lidar() {
        let cfg = SimConfig::default();
        let events = timeline(&cfg);
        let lidar0 = &cfg.rig.lidars[0];
        let theta_l = lidar0.sweep_end_azimuth_ego();
        let sweeps: Vec<(usize, Nanos)> = events
            .iter()
            .filter_map(|e| match *e {
                Event::Lidar { sensor: 0, k, t_l } => Some((k, t_l)),
                _ => None,
            })
            .collect();
        assert_eq!(
            sweeps.len(),
            (cfg.duration_s * lidar0.rate_hz).round() as usize
        );
        let mut checked = 0;
        for e in &events {
            if let Event::Camera { sensor, k, t_c } = *e {
                let t_l = sweeps[k].1 as f64 * 1e-9;
                let theta_c = cfg.rig.cameras[sensor].heading_ego();
                let d = (theta_l - theta_c).rem_euclid(std::f64::consts::TAU);
                // Paper eq. 3 with the LiDAR period 0.1 s.
                let expected = t_l - 0.1 * d / std::f64::consts::TAU;
                assert!(
                    (t_c as f64 * 1e-9 - expected).abs() < 1e-6,
                    "camera {sensor} frame {k}"
                );
                assert!(t_c <= sweeps[k].1 && sweeps[k].1 - t_c < 100_000_000);
                checked += 1;
            }
        }
        assert_eq!(checked, sweeps.len() * cfg.rig.cameras.len());
    }

    #[test]
    fn radars_fire_at_their_own_rates_and_offsets() {
        let cfg = SimConfig::default();
        let events = timeline(&cfg);
        for (i, r) in cfg.rig.radars.iter().enumerate() {
            let times: Vec<Nanos> = events
                .iter()
                .filter_map(|e| match *e {
                    Event::Radar { sensor, t_r, .. } if sensor == i => Some(t_r),
                    _ => None,
                })
                .collect();
            let expected = (cfg.duration_s - r.firing_offset_s) * r.rate_hz;
            assert!((times.len() as f64 - expected).abs() <= 1.5, "radar {i}");
            assert_eq!(times[0], T_START + to_nanos(r.firing_offset_s));
        }
    }

    #[test]
    fn poses_cover_the_segment_at_100_hz() {
        let cfg = SimConfig::default();
        let poses: Vec<Nanos> = timeline(&cfg)
            .iter()
            .filter_map(|e| match *e {
                Event::Pose { t, .. } => Some(t),
                _ => None,
            })
            .collect();
        assert!(poses.windows(2).all(|w| w[1] - w[0] == POSE_PERIOD));
        assert_eq!(poses[0], T_START - POSE_LEAD);
        assert!(*poses.last().unwrap() >= T_START + to_nanos(cfg.duration_s));
    }
}
