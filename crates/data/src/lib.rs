//! Sample assembly for stalefusion: turns logs (from the simulator or a fleet, in the layout of
//! `docs/log-format.md`) into training and evaluation samples as plain arrays, exactly as the
//! paper describes (§2.1, §2.2): motion compensation to the camera time, the per-point time
//! offset feature `dt = T_C - T_i`, the stale-sensor augmentation, perspective-view pillars.
//!
//! **Role and dependencies.** This crate may depend on `geom`, `logs` and `config` (and on
//! general crates: nalgebra, image, rand, rayon, serde). It knows nothing of tensors or Burn:
//! it produces `Vec<f32>` arrays with documented shapes, and one module, [`batcher`], turns
//! them into Burn tensors. The simulator is only a dev-dependency (tests and benches).
//!
//! # Samples
//!
//! One sample = one camera image plus the LiDAR and radar points that project into it at the
//! camera time `T_C`, for every camera of the rig (a single-camera model trained with images
//! from all cameras). Samples are keyed by ([`SampleKey`]) log, sweep of the primary LiDAR (the
//! segment metadata's `primary_lidar`, else the first LiDAR by name) and camera. The modes
//! ([`Mode`]):
//!
//! - `synchronized`: the camera frame phase-locked to the sweep: the newest frame captured at
//!   or before `T_L` (the simulator and a phase-locked rig put it at
//!   `T_C = T_L - 0.1 (θ_L - θ_C) / 2π`, less than one period before `T_L`); the radar buffer
//!   ends at the newest radar scan captured at or before `T_L`.
//! - `stale`: fixed staleness per modality: the frame closest to `T_C - camera_s`, the sweep
//!   closest to `T_L - lidar_s`, the buffer end moved to `T_R - radar_s`.
//! - `augmented`: with probability `P_S` the frame closest to `T' = T_C + δt`,
//!   `δt ~ U(-t_J, t_J)` (older = stale camera, newer = stale LiDAR), LiDAR and labels
//!   unchanged; radar independently with its own `δt` moving the buffer end to `T_R + δt`.
//! - `on_vehicle`: what had arrived (`log_time <= d`) by the decision time `d = T_L + budget`,
//!   cycle by cycle: every LiDAR's and the camera's newest arrived message captured no later
//!   than this cycle's `T_L` (an older, stale one when this cycle's is late), and the radar
//!   scans that had arrived by `d`.
//!
//! A radar buffer is made of whole scans (a scan's time is its newest point): its end `T_R` is
//! the newest scan captured at or before the buffer end asked for, and it holds every point
//! captured in `(T_R - radar_buffer_s, T_R]`. Staleness is reported per sample (paper eq. 1,
//! [`Staleness`]).
//!
//! # Points
//!
//! Every point goes sensor → ego (extrinsic) at `T_i` → ego at `T_C` by
//! `H(T_C <- T_i) = pose(T_C)^-1 pose(T_i)` (paper eq. 2, interpolated ego poses) → camera
//! frame → pinhole projection, and is kept only inside the image. Points with a non-finite
//! coordinate, time or attribute, or outside the pose track, are dropped and counted, with one
//! warning per modality in [`Sample::warnings`]. Features ([`LIDAR_FEATURES`],
//! [`RADAR_FEATURES`]): LiDAR `[x, y, z, intensity, range, dt]`, radar
//! `[x, y, z, rcs, snr, doppler, doppler_interval, dt]`, positions in the camera frame at
//! `T_C`, `range` the distance from the camera centre; `dt` is left out when
//! `dt_feature = false`. Compensation is to `T_C` (the first image row); the rolling shutter's
//! later rows are not modelled.
//!
//! # Labels and the ignore rule
//!
//! The label set closest to the key's sweep time `T_L` is moved to the used frame's `T_C`
//! with constant velocity (world frame), expressed in the camera frame (its velocity is the
//! world-frame velocity in camera axes), and projected ([`stalefusion_geom::Box3::project_to_image`],
//! clipped). Each object then is:
//!
//! - **dropped** when its projection misses the image (entirely behind the camera, or its
//!   hull outside the image);
//! - **ignore** when its clipped 2D box is narrower or lower than `ignore.min_box_px`, or fewer
//!   than `ignore.min_lidar_points` LiDAR points (or `ignore.min_radar_points` radar points)
//!   of the sample lie in its 3D box grown by
//!   `ignore.box_margin_m` (each point tested against the box where the object was at the
//!   point's own capture time, `centre - v dt_i`, so stale points of a moving object still
//!   count), or less than `ignore.min_visible_fraction` of its unclipped 2D box is inside the
//!   image;
//! - a **positive** otherwise.
//!
//! # Pillars
//!
//! The image grid at stride `s` defines the pillars; see [`pillars`] for the layout
//! `(P, N, F + 5)` and the augmentations.
//!
//! # Determinism
//!
//! Every random choice of a sample comes from a stream seeded by `(seed, epoch, index)`
//! ([`sample_seed`]); a [`Loader`] yields the same batches for any number of workers.

pub mod batcher;
pub mod config;
pub mod dataset;
mod error;
pub mod image;
pub mod labels;
pub mod loader;
pub mod pillars;
pub mod points;
pub mod sample;
pub mod stats;

pub use batcher::{BOX3_VALUES, SampleBatch, SampleBatcher, to_tensors};
pub use config::{
    IgnoreRule, LIDAR_DEPTH_FEATURE, LIDAR_FEATURES, LabelTiming, MAX_LABEL_GAP_S, Mode,
    Normalization, PILLAR_EXTRA_FEATURES, RADAR_FEATURES, Reference, SampleConfig,
    point_feature_scale,
};
pub use dataset::{DEFAULT_OPEN_READERS, Dataset};
pub use error::{DataError, Result};
pub use image::{ImageArray, decode_jpeg, decode_jpeg_resized};
pub use labels::{Evidence, Target, interpolate_labels, targets_at};
pub use loader::{Batch, Loader, LoaderConfig, epoch_order, epoch_order_windowed, sample_seed};
pub use pillars::{Pillars, bin_points, grid_size};
pub use points::{CameraAtTc, PointSet, PointStats, project_sweep};
pub use sample::{Jitter, Sample, SampleKey, SampleMeta, StageTimes, Staleness};
pub use stats::{Stats, Summary};
