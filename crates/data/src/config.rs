//! The sample-assembly config: which mode assembles samples, which features points carry, how
//! points are binned into pillars, which labels are ignored, how images are normalized.
//!
//! Every field has a default, so an empty TOML table is a valid config:
//!
//! ```toml
//! dt_feature = true
//! radar_buffer_s = 1.0
//!
//! [mode]
//! kind = "augmented"   # synchronized | stale | augmented | on_vehicle
//! p_s = 0.5
//! t_j = 0.1
//! ```

use serde::{Deserialize, Serialize};
use std::path::Path;

/// How a sample's camera frame, LiDAR sweep(s) and radar buffer are chosen (DESIGN.md, paper
/// §2.1 and §2.2). Times are seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Mode {
    /// The camera frame phase-locked to the sweep (the newest frame captured at or before
    /// `T_L`, i.e. `T_C = T_L - 0.1 (θ_L - θ_C) / 2π`) and the radar buffer ending at the newest
    /// radar scan captured at or before `T_L`.
    #[default]
    Synchronized,
    /// Fixed per-modality staleness `t^s` (paper eq. 1), any combination: the camera frame
    /// closest to `T_C - camera_s`, the sweep closest to `T_L - lidar_s`, the radar buffer
    /// ending at the newest scan captured at or before `T_R - radar_s`. A negative value takes
    /// newer data (that modality ahead of the others, i.e. the others stale relative to it).
    Stale {
        /// Camera staleness, seconds (0.1 = the frame one period older).
        #[serde(default)]
        camera_s: f64,
        /// LiDAR staleness, seconds (0.1 = the sweep one period older).
        #[serde(default)]
        lidar_s: f64,
        /// Radar staleness, seconds: the buffer end `T_R` moves back this much.
        #[serde(default)]
        radar_s: f64,
    },
    /// The paper's stale-sensor augmentation: with probability `p_s` the sample is stale: the
    /// camera frame closest to `T' = T_C + δt`, `δt ~ U(-t_j, t_j)` (older = stale camera,
    /// newer = stale LiDAR), LiDAR and labels unchanged; radar independently with its own `δt`
    /// moving the buffer end to `T_R + δt` (both jitters apply to the same stale samples,
    /// drawn independently). Otherwise the sample is synchronized. At the ends of a log the
    /// closest frame to `T'` may be the synchronized one.
    Augmented {
        /// Probability `P_S` that a sample is made stale (the stale-over-original ratio).
        #[serde(default = "default_p_s")]
        p_s: f64,
        /// Maximum jitter `t_J`, seconds.
        #[serde(default = "default_t_j")]
        t_j: f64,
        /// Whether stale samples also jitter the radar buffer end.
        #[serde(default = "default_true")]
        radar_jitter: bool,
    },
    /// What had arrived at the perception computer (`log_time <=` the decision time
    /// `d = T_L + budget_s`), cycle by cycle: the newest LiDAR sweep and camera frame captured
    /// no later than this cycle's `T_L` (this cycle's if it has arrived, an older, stale one if
    /// not; never the next cycle's), and the radar scans that had arrived by `d`. The
    /// staleness of each modality is reported with the sample.
    OnVehicle {
        /// Time from the sweep end `T_L` to the decision, seconds.
        #[serde(default = "default_budget_s")]
        budget_s: f64,
    },
}

impl Mode {
    /// Parses a mode as sets and tools name it: `synchronized`, `camera-stale-<ms>ms`,
    /// `lidar-stale-<ms>ms`, `radar-stale-<ms>ms` (milliseconds, may be negative or
    /// fractional), `augmented`, `on-vehicle`. `augmented` and `on-vehicle` keep the
    /// parameters of `base` when it is of that kind, else take the defaults.
    pub fn from_name(name: &str, base: &Mode) -> Result<Mode, String> {
        let stale_s = |prefix: &str| -> Option<Result<f64, String>> {
            let ms = name.strip_prefix(prefix)?.strip_suffix("ms")?;
            Some(match ms.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v / 1000.0),
                _ => Err(format!(
                    "mode {name:?}: {ms:?} is not a number of milliseconds"
                )),
            })
        };
        if let Some(s) = stale_s("camera-stale-") {
            return s.map(|camera_s| Mode::Stale {
                camera_s,
                lidar_s: 0.0,
                radar_s: 0.0,
            });
        }
        if let Some(s) = stale_s("lidar-stale-") {
            return s.map(|lidar_s| Mode::Stale {
                camera_s: 0.0,
                lidar_s,
                radar_s: 0.0,
            });
        }
        if let Some(s) = stale_s("radar-stale-") {
            return s.map(|radar_s| Mode::Stale {
                camera_s: 0.0,
                lidar_s: 0.0,
                radar_s,
            });
        }
        match name {
            "synchronized" => Ok(Mode::Synchronized),
            "augmented" => Ok(match base {
                Mode::Augmented { .. } => *base,
                _ => Mode::Augmented {
                    p_s: default_p_s(),
                    t_j: default_t_j(),
                    radar_jitter: true,
                },
            }),
            "on-vehicle" => Ok(match base {
                Mode::OnVehicle { .. } => *base,
                _ => Mode::OnVehicle {
                    budget_s: default_budget_s(),
                },
            }),
            other => Err(format!(
                "unknown mode {other:?}: expected synchronized, camera-stale-<ms>ms, \
                 lidar-stale-<ms>ms, radar-stale-<ms>ms, augmented or on-vehicle"
            )),
        }
    }
}

fn default_p_s() -> f64 {
    0.5
}
fn default_t_j() -> f64 {
    0.1
}
fn default_true() -> bool {
    true
}
fn default_budget_s() -> f64 {
    // Covers the nominal LiDAR delay (35 ms + jitter) and most of the busy one (45 ms + jitter).
    0.08
}

impl Mode {
    /// The mode's name as written in configs (`synchronized`, `stale`, `augmented`,
    /// `on_vehicle`).
    pub fn name(&self) -> &'static str {
        match self {
            Mode::Synchronized => "synchronized",
            Mode::Stale { .. } => "stale",
            Mode::Augmented { .. } => "augmented",
            Mode::OnVehicle { .. } => "on_vehicle",
        }
    }
}

/// Which ground-truth boxes become `ignore` targets (neither positives nor negatives for the
/// loss). A box whose projection misses the image (or that is entirely behind the camera) is
/// dropped; a kept box is ignored when any of these holds (see the crate docs for the rule).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IgnoreRule {
    /// Smallest width and height of the clipped 2D box, pixels.
    pub min_box_px: f64,
    /// Fewest LiDAR points of the sample inside the 3D box. Three, as KITTI-style benchmarks
    /// use: an object with one or two returns cannot be localized, so it is not counted as a
    /// miss.
    pub min_lidar_points: usize,
    /// Fewest radar points of the sample inside the 3D box (0: radar does not decide).
    pub min_radar_points: usize,
    /// Smallest fraction of the unclipped 2D box area inside the image (truncation).
    pub min_visible_fraction: f64,
    /// Slack around the 3D box when counting points inside it, metres.
    pub box_margin_m: f64,
}

impl Default for IgnoreRule {
    fn default() -> Self {
        Self {
            min_box_px: 4.0,
            min_lidar_points: 3,
            min_radar_points: 0,
            min_visible_fraction: 0.1,
            box_margin_m: 0.2,
        }
    }
}

/// Per-channel image normalization `x' = (x / 255 - mean) / std` (RGB order).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Normalization {
    /// Channel means on the `[0, 1]` scale.
    pub mean: [f32; 3],
    /// Channel standard deviations on the `[0, 1]` scale.
    pub std: [f32; 3],
}

impl Default for Normalization {
    fn default() -> Self {
        // ImageNet statistics, as the YOLOX / DINO backbones expect.
        Self {
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }
}

/// The time a sample's points and labels are placed at when its camera frame is not the
/// on-time one (a stale mode, an augmented stale sample, a late frame on the vehicle).
/// docs/data.md, "Reference convention".
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reference {
    /// The paper's: LiDAR and radar points are motion-compensated to, and projected with, the
    /// on-time camera time `T_C` of the sample's cycle (the phase-locked frame's) and its pose,
    /// the labels are at that `T_C`, and only the camera pixels come from the other frame;
    /// `dt = T_C - T_i` is measured against the capture time of the frame actually used, so it
    /// tells the model that the image is stale. A stale or newer image is then misaligned
    /// with the points by the ego motion between the two frames.
    #[default]
    OnTime,
    /// Everything at the capture time of the frame used (points compensated and labels moved
    /// to it): the "motion update" approach; only moving objects disagree with the image.
    Capture,
}

impl Reference {
    /// The name in configs and tables: `on-time` or `capture`.
    pub fn name(self) -> &'static str {
        match self {
            Reference::OnTime => "on-time",
            Reference::Capture => "capture",
        }
    }

    /// Parses [`Reference::name`].
    pub fn from_name(name: &str) -> Result<Self, String> {
        match name {
            "on-time" => Ok(Reference::OnTime),
            "capture" => Ok(Reference::Capture),
            other => Err(format!(
                "unknown reference convention {other:?}: expected on-time or capture"
            )),
        }
    }
}

/// Which sweeps of a labelled log make samples, and where their labels come from. Logs
/// labelled at every sweep (the simulator's) give the same samples either way; logs labelled
/// at sparse keyframes (nuScenes: 2 Hz against a 20 Hz LiDAR) differ. docs/data.md, "Label
/// timing".
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LabelTiming {
    /// Only sweeps with a label set within half a LiDAR period of their `T_L`.
    #[default]
    Keyframes,
    /// Also the sweeps between two label sets at most [`MAX_LABEL_GAP_S`] apart, with boxes
    /// interpolated by track between them.
    Interpolated,
}

/// The longest gap between two label sets that [`LabelTiming::Interpolated`] fills, seconds
/// (the nuScenes devkit's limit for velocities from neighbouring annotations).
pub const MAX_LABEL_GAP_S: f64 = 1.5;

impl LabelTiming {
    /// The name in configs: `keyframes` or `interpolated`.
    pub fn name(self) -> &'static str {
        match self {
            LabelTiming::Keyframes => "keyframes",
            LabelTiming::Interpolated => "interpolated",
        }
    }
}

/// How samples are assembled from logs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SampleConfig {
    /// The assembly mode.
    pub mode: Mode,
    /// Where points and labels are placed when the camera frame used is not the on-time one.
    pub reference: Reference,
    /// Which sweeps of a labelled log make samples (keyframes, or interpolated between them).
    pub labels: LabelTiming,
    /// Whether LiDAR and radar points carry the time offset feature `dt = T_C - T_i` (the
    /// paper's first contribution; `false` for the ablation without it).
    pub dt_feature: bool,
    /// Length of the radar buffer ending at `T_R`, seconds.
    pub radar_buffer_s: f64,
    /// Cameras to make samples from (empty = every camera of each log).
    pub cameras: Vec<String>,
    /// Every camera image resampled on load to `[width, height]` pixels, intrinsics scaled to
    /// match (both multiples of 32 for the detector); unset keeps the logs' size.
    pub image_size: Option<[u32; 2]>,
    /// Most LiDAR points per pillar `N`; more are subsampled reproducibly.
    pub lidar_points_per_pillar: usize,
    /// Most radar points per pillar.
    pub radar_points_per_pillar: usize,
    /// Pillar grid stride in pixels: a pillar is the frustum behind one `stride x stride` cell.
    pub stride: u32,
    /// Which labels are ignored.
    pub ignore: IgnoreRule,
    /// Image normalization.
    pub normalize: Normalization,
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            mode: Mode::default(),
            reference: Reference::default(),
            labels: LabelTiming::default(),
            dt_feature: true,
            radar_buffer_s: 1.0,
            cameras: Vec::new(),
            image_size: None,
            lidar_points_per_pillar: 32,
            radar_points_per_pillar: 8,
            stride: 8,
            ignore: IgnoreRule::default(),
            normalize: Normalization::default(),
        }
    }
}

impl SampleConfig {
    /// Loads a config file (TOML); errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self, stalefusion_config::ConfigError> {
        let cfg: SampleConfig = stalefusion_config::load(path)?;
        cfg.validate()
            .map_err(|m| stalefusion_config::value_error(path, m))?;
        Ok(cfg)
    }

    /// Checks values that parse but make no sense; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        let finite_nonneg = |key: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!("{key} must be a finite value >= 0, got {v}"))
            }
        };
        match self.mode {
            Mode::Synchronized => {}
            Mode::Stale {
                camera_s,
                lidar_s,
                radar_s,
            } => {
                // Negative staleness: that modality newer than the others.
                for (key, v) in [
                    ("mode.camera_s", camera_s),
                    ("mode.lidar_s", lidar_s),
                    ("mode.radar_s", radar_s),
                ] {
                    if !v.is_finite() {
                        return Err(format!("{key} must be finite, got {v}"));
                    }
                }
            }
            Mode::Augmented { p_s, t_j, .. } => {
                if !(0.0..=1.0).contains(&p_s) {
                    return Err(format!("mode.p_s must be in [0, 1], got {p_s}"));
                }
                finite_nonneg("mode.t_j", t_j)?;
                if t_j > 10.0 {
                    return Err(format!("mode.t_j must be at most 10 s, got {t_j}"));
                }
            }
            Mode::OnVehicle { budget_s } => finite_nonneg("mode.budget_s", budget_s)?,
        }
        if !(self.radar_buffer_s.is_finite() && self.radar_buffer_s > 0.0) {
            return Err(format!(
                "radar_buffer_s must be > 0, got {}",
                self.radar_buffer_s
            ));
        }
        if self.lidar_points_per_pillar == 0 || self.radar_points_per_pillar == 0 {
            return Err("lidar_points_per_pillar and radar_points_per_pillar must be >= 1".into());
        }
        if self.stride == 0 {
            return Err("stride must be >= 1".into());
        }
        if self
            .image_size
            .is_some_and(|[w, h]| w == 0 || h == 0 || w > 8192 || h > 8192)
        {
            return Err(format!(
                "image_size must be [width, height] in 1..=8192 pixels, got {:?}",
                self.image_size
            ));
        }
        let ig = &self.ignore;
        finite_nonneg("ignore.min_box_px", ig.min_box_px)?;
        finite_nonneg("ignore.box_margin_m", ig.box_margin_m)?;
        if !(0.0..=1.0).contains(&ig.min_visible_fraction) {
            return Err(format!(
                "ignore.min_visible_fraction must be in [0, 1], got {}",
                ig.min_visible_fraction
            ));
        }
        for (i, s) in self.normalize.std.iter().enumerate() {
            if !(s.is_finite() && *s > 0.0) {
                return Err(format!("normalize.std[{i}] must be > 0, got {s}"));
            }
        }
        if self.normalize.mean.iter().any(|m| !m.is_finite()) {
            return Err("normalize.mean must be finite".into());
        }
        Ok(())
    }

    /// Names of the LiDAR point features, in column order.
    pub fn lidar_feature_names(&self) -> &'static [&'static str] {
        if self.dt_feature {
            &LIDAR_FEATURES
        } else {
            &LIDAR_FEATURES[..LIDAR_FEATURES.len() - 1]
        }
    }

    /// Names of the radar point features, in column order.
    pub fn radar_feature_names(&self) -> &'static [&'static str] {
        if self.dt_feature {
            &RADAR_FEATURES
        } else {
            &RADAR_FEATURES[..RADAR_FEATURES.len() - 1]
        }
    }
}

/// LiDAR point features: camera-frame position (m), intensity, range from the camera (m),
/// `dt = T_C - T_i` (s). `dt` is last so the ablation drops the last column.
pub const LIDAR_FEATURES: [&str; 6] = ["x", "y", "z", "intensity", "range", "dt"];

/// The LiDAR feature the detector reads depth from: `z`, the distance along the camera axis.
pub const LIDAR_DEPTH_FEATURE: usize = 2;

/// Radar point features: camera-frame position (m), RCS (dBsm), SNR (dB), Doppler (m/s),
/// Doppler interval (m/s), `dt` (s).
pub const RADAR_FEATURES: [&str; 8] = [
    "x",
    "y",
    "z",
    "rcs",
    "snr",
    "doppler",
    "doppler_interval",
    "dt",
];

/// The extra per-point features of a pillar: offsets to the pillar's point mean (x, y, z, m)
/// and to the cell centre (u, v, pixels).
pub const PILLAR_EXTRA_FEATURES: [&str; 5] =
    ["dx_mean", "dy_mean", "dz_mean", "du_cell", "dv_cell"];

/// The fixed factor a point feature named `name` (of [`LIDAR_FEATURES`], [`RADAR_FEATURES`]
/// or [`PILLAR_EXTRA_FEATURES`]) is multiplied by before the pillar encoder, so that all enter
/// at a comparable scale (docs/data.md): lateral and vertical positions per 10 m, depth and
/// range per 40 m, `dt` per 0.1 s (one LiDAR period), RCS and SNR per 10 dB(sm), Doppler per
/// 10 m/s, the cell offsets per 4 px (half a stride-8 cell); intensity and the offsets to the
/// pillar mean (metres, small) as they are. An unknown name keeps its value (1).
pub fn point_feature_scale(name: &str) -> f32 {
    match name {
        "x" | "y" => 0.1,
        "z" | "range" => 1.0 / 40.0,
        "dt" => 10.0,
        "rcs" | "snr" | "doppler" | "doppler_interval" => 0.1,
        "du_cell" | "dv_cell" => 0.25,
        _ => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<SampleConfig, String> {
        stalefusion_config::from_str::<SampleConfig>(text, Path::new("test.toml"))
            .map_err(|e| e.to_string())
            .and_then(|c| c.validate().map(|()| c))
    }

    #[test]
    fn modes_parse_from_set_names() {
        let sync = Mode::Synchronized;
        assert_eq!(
            Mode::from_name("camera-stale-100ms", &sync),
            Ok(Mode::Stale {
                camera_s: 0.1,
                lidar_s: 0.0,
                radar_s: 0.0
            })
        );
        assert_eq!(
            Mode::from_name("lidar-stale--50ms", &sync),
            Ok(Mode::Stale {
                camera_s: 0.0,
                lidar_s: -0.05,
                radar_s: 0.0
            })
        );
        let busy = Mode::OnVehicle { budget_s: 0.12 };
        assert_eq!(Mode::from_name("on-vehicle", &busy), Ok(busy));
        assert_eq!(
            Mode::from_name("on-vehicle", &sync),
            Ok(Mode::OnVehicle { budget_s: 0.08 })
        );
        assert!(Mode::from_name("radar-stale-xms", &sync).is_err());
        let err = Mode::from_name("sync", &sync).unwrap_err();
        assert!(
            err.contains("\"sync\"") && err.contains("synchronized"),
            "{err}"
        );
    }

    #[test]
    fn empty_config_is_the_default() {
        assert_eq!(parse("").unwrap(), SampleConfig::default());
    }

    #[test]
    fn modes_parse_with_defaults() {
        let c = parse("[mode]\nkind = \"augmented\"\np_s = 1.0\n").unwrap();
        assert_eq!(
            c.mode,
            Mode::Augmented {
                p_s: 1.0,
                t_j: 0.1,
                radar_jitter: true
            }
        );
        let c = parse("[mode]\nkind = \"stale\"\ncamera_s = 0.1\n").unwrap();
        assert_eq!(
            c.mode,
            Mode::Stale {
                camera_s: 0.1,
                lidar_s: 0.0,
                radar_s: 0.0
            }
        );
        let c = parse("[mode]\nkind = \"on_vehicle\"\n").unwrap();
        assert_eq!(c.mode, Mode::OnVehicle { budget_s: 0.08 });
        assert_eq!(c.mode.name(), "on_vehicle");
    }

    #[test]
    fn unknown_keys_and_bad_values_are_named() {
        let e = parse("dt_feture = false\n").unwrap_err();
        assert!(e.contains("dt_feture"), "{e}");
        let e = parse("[mode]\nkind = \"stale\"\ncamera = 0.1\n").unwrap_err();
        assert!(e.contains("camera"), "{e}");
        let e = parse("[mode]\nkind = \"augmented\"\np_s = 1.5\n").unwrap_err();
        assert!(e.contains("mode.p_s"), "{e}");
        let e = parse("stride = 0\n").unwrap_err();
        assert!(e.contains("stride"), "{e}");
        let e = parse("[mode]\nkind = \"sometimes\"\n").unwrap_err();
        assert!(e.contains("sometimes"), "{e}");
    }

    #[test]
    fn label_timing_defaults_to_keyframes() {
        assert_eq!(SampleConfig::default().labels, LabelTiming::Keyframes);
        let c = parse("labels = \"interpolated\"\n").unwrap();
        assert_eq!(c.labels, LabelTiming::Interpolated);
        let e = parse("labels = \"nearest\"\n").unwrap_err();
        assert!(e.contains("nearest") && e.contains("labels"), "{e}");
    }

    #[test]
    fn the_reference_convention_defaults_to_the_papers() {
        assert_eq!(SampleConfig::default().reference, Reference::OnTime);
        let c = parse("reference = \"capture\"\n").unwrap();
        assert_eq!(c.reference, Reference::Capture);
        for r in [Reference::OnTime, Reference::Capture] {
            assert_eq!(Reference::from_name(r.name()), Ok(r));
        }
        let e = parse("reference = \"camera\"\n").unwrap_err();
        assert!(e.contains("camera") && e.contains("reference"), "{e}");
        assert!(Reference::from_name("ontime").is_err());
    }

    #[test]
    fn dt_ablation_drops_the_last_column() {
        let mut c = SampleConfig::default();
        assert_eq!(c.lidar_feature_names().last(), Some(&"dt"));
        c.dt_feature = false;
        assert_eq!(c.lidar_feature_names(), &LIDAR_FEATURES[..5]);
        assert_eq!(c.radar_feature_names().len(), 7);
    }
}
