//! One assembled sample: a camera image, the LiDAR and radar points that project into it at
//! `T_C` (as points and as pillars), the targets, and what was chosen (times, staleness).

use std::path::PathBuf;
use std::time::Duration;

use stalefusion_geom::{CameraModel, Nanos};

use crate::config::Reference;
use crate::image::ImageArray;
use crate::labels::Target;
use crate::pillars::Pillars;
use crate::points::{PointSet, PointStats};

/// Identifies a sample: a log, a sweep of its primary LiDAR, a camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SampleKey {
    /// Index of the log in the dataset.
    pub log: u32,
    /// Index of the sweep in the primary LiDAR's time index.
    pub sweep: u32,
    /// Index of the camera among the log's cameras.
    pub camera: u16,
}

/// Staleness of each modality, paper eq. 1: `t^s_X = T_X(on-time) - T_X(current)`, seconds.
///
/// The on-time set is the synchronized one of the newest pairing the sample uses: with `T_ref`
/// the latest of the key's sweep time, the used sweep's `T_L`, and the sweep time paired with
/// the used camera frame (`T_C + phase`), the on-time LiDAR is the sweep at `T_ref`, the
/// on-time camera frame `T_ref - phase`, the on-time radar the newest scan captured by
/// `T_ref`. So a camera frame one period old gives `camera_s = 0.1`, a frame one period newer
/// than the sweep gives `lidar_s = 0.1` (the LiDAR is stale relative to the camera).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Staleness {
    /// Camera staleness, seconds.
    pub camera_s: f64,
    /// LiDAR staleness (primary LiDAR), seconds; `None` without LiDAR data.
    pub lidar_s: Option<f64>,
    /// Radar staleness of the buffer end `T_R`, seconds (negative: newer than on-time);
    /// `None` without radar data.
    pub radar_s: Option<f64>,
}

/// The random draws of an `augmented` sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jitter {
    /// Whether the sample was made stale (probability `P_S`).
    pub stale: bool,
    /// Camera query jitter `δt`, seconds (`T' = T_C + δt`).
    pub camera_s: f64,
    /// Radar buffer-end jitter, seconds (`None` when radar jitter is off).
    pub radar_s: Option<f64>,
}

/// What a sample was assembled from.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleMeta {
    /// The log.
    pub log: PathBuf,
    /// Camera name.
    pub camera: String,
    /// Assembly mode name.
    pub mode: &'static str,
    /// `T_L` of the key's sweep (the sweep the sample is for), ns.
    pub t_l: Nanos,
    /// `T_C` of the camera frame used (the image), ns; `dt` is measured against it.
    pub t_c: Nanos,
    /// The time points and labels are at, ns: the on-time `T_C` of the key's cycle under
    /// [`Reference::OnTime`], `t_c` under [`Reference::Capture`]. Detections are at this time.
    pub t_ref: Nanos,
    /// The reference convention the sample was assembled with.
    pub reference: Reference,
    /// `T_C` of the on-time (synchronized) camera frame, ns.
    pub t_c_on_time: Nanos,
    /// `T_L` of the primary LiDAR sweep used, ns.
    pub lidar_t_l: Option<Nanos>,
    /// `T_R` = capture time of the newest radar point in the buffer, ns.
    pub t_r: Option<Nanos>,
    /// Time of the label set used, ns.
    pub label_time: Option<Nanos>,
    /// Decision time `d` (`on_vehicle` mode), ns.
    pub decision_time: Option<Nanos>,
    /// Staleness of each modality.
    pub staleness: Staleness,
    /// The augmentation draws (`augmented` mode).
    pub jitter: Option<Jitter>,
}

/// Wall time spent in each stage of assembling one sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Reading the camera frame (chunk decompression, protobuf decoding).
    pub read_camera: Duration,
    /// Reading the LiDAR sweeps.
    pub read_lidar: Duration,
    /// Reading the radar scans of the buffer.
    pub read_radar: Duration,
    /// Reading the label set.
    pub read_labels: Duration,
    /// JPEG decode and normalization.
    pub jpeg: Duration,
    /// Point transforms into the camera frame (motion compensation).
    pub transform: Duration,
    /// Projection, bounds check and feature writing.
    pub projection: Duration,
    /// Pillar binning.
    pub pillars: Duration,
    /// Label transforms and the ignore rule.
    pub labels: Duration,
    /// Everything, end to end.
    pub total: Duration,
}

impl StageTimes {
    /// All reading: camera, LiDAR, radar, labels.
    pub fn read(&self) -> Duration {
        self.read_camera + self.read_lidar + self.read_radar + self.read_labels
    }

    /// Adds another sample's times.
    pub fn add(&mut self, o: &StageTimes) {
        self.read_camera += o.read_camera;
        self.read_lidar += o.read_lidar;
        self.read_radar += o.read_radar;
        self.read_labels += o.read_labels;
        self.jpeg += o.jpeg;
        self.transform += o.transform;
        self.projection += o.projection;
        self.pillars += o.pillars;
        self.labels += o.labels;
        self.total += o.total;
    }
}

/// One training / evaluation sample as plain arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Which sample this is.
    pub key: SampleKey,
    /// What it was assembled from.
    pub meta: SampleMeta,
    /// The camera's intrinsics and timing.
    pub camera: CameraModel,
    /// The normalized image `[3, H, W]`.
    pub image: ImageArray,
    /// LiDAR points (all LiDARs merged) inside the image at `T_C`.
    pub lidar: PointSet,
    /// Radar points of the buffer (all radars merged) inside the image at `T_C`.
    pub radar: PointSet,
    /// What happened to the LiDAR input points.
    pub lidar_stats: PointStats,
    /// What happened to the radar input points.
    pub radar_stats: PointStats,
    /// LiDAR pillars.
    pub lidar_pillars: Pillars,
    /// Radar pillars.
    pub radar_pillars: Pillars,
    /// Ground truth at `T_C` (empty when the log has no labels).
    pub targets: Vec<Target>,
    /// Whether the log has labels at all.
    pub labeled: bool,
    /// Problems that did not stop the sample (missing modality, dropped points, ...).
    pub warnings: Vec<String>,
    /// Time spent per stage.
    pub times: StageTimes,
}

impl Sample {
    /// A 64-bit digest of everything in the sample except [`Sample::times`]: equal digests
    /// mean equal samples (for determinism checks).
    pub fn digest(&self) -> u64 {
        let mut h = Fnv::default();
        let k = &self.key;
        h.u64(k.log as u64);
        h.u64(k.sweep as u64);
        h.u64(k.camera as u64);
        let m = &self.meta;
        h.bytes(m.log.to_string_lossy().as_bytes());
        h.bytes(m.camera.as_bytes());
        h.bytes(m.mode.as_bytes());
        h.bytes(m.reference.name().as_bytes());
        for t in [m.t_l, m.t_c, m.t_ref, m.t_c_on_time] {
            h.u64(t);
        }
        for t in [m.lidar_t_l, m.t_r, m.label_time, m.decision_time] {
            h.u64(t.map_or(u64::MAX, |x| x));
        }
        h.f64(m.staleness.camera_s);
        h.f64(m.staleness.lidar_s.unwrap_or(f64::NAN));
        h.f64(m.staleness.radar_s.unwrap_or(f64::NAN));
        if let Some(j) = m.jitter {
            h.u64(j.stale as u64);
            h.f64(j.camera_s);
            h.f64(j.radar_s.unwrap_or(f64::NAN));
        }
        h.f32s(&self.image.data);
        for set in [&self.lidar, &self.radar] {
            h.f32s(&set.features);
            h.f32s(set.uv.as_flattened());
            h.f32s(&set.dt);
        }
        for p in [&self.lidar_pillars, &self.radar_pillars] {
            h.f32s(&p.features);
            h.bytes(&p.mask);
            for &c in &p.cells {
                h.u64(c as u64);
            }
            for &c in &p.point_index {
                h.u64(c as u64);
            }
        }
        for t in &self.targets {
            h.u64(t.class.index() as u64);
            h.u64(t.track_id);
            h.f32s(&t.box2_array());
            h.f32s(&t.box3_array());
            h.u64(t.ignore as u64);
            h.u64(t.lidar_points as u64);
            h.u64(t.radar_points as u64);
        }
        for w in &self.warnings {
            h.bytes(w.as_bytes());
        }
        h.0
    }
}

/// FNV-1a, 64 bit.
struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
        // Length separator, so concatenations differ.
        self.u64_raw(b.len() as u64);
    }
    fn u64_raw(&mut self, v: u64) {
        for x in v.to_le_bytes() {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn u64(&mut self, v: u64) {
        self.u64_raw(v);
    }
    fn f64(&mut self, v: f64) {
        self.u64_raw(v.to_bits());
    }
    fn f32s(&mut self, v: &[f32]) {
        for x in v {
            self.0 ^= x.to_bits() as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
        self.u64_raw(v.len() as u64);
    }
}
