//! The stalefusion sensor simulator: a procedural driving world and a sensor rig (spinning
//! LiDARs, rolling-shutter cameras, radars) with a latency model, writing one stalefusion log
//! (`.mcap`) per segment. Depends on `geom` (time, poses, cameras, boxes) and `logs` (the log
//! writer) only; nothing here knows of samples, tensors or models.
//!
//! One segment, from config to log bytes:
//!
//! ```text
//! config::SimConfig ─ world::generate(seed) ─ scene::World ─┐
//!   (TOML)             roads · clutter · spawn ·            │ sensors at their instants
//!                      traffic (IDM, 100 Hz)                ▼
//!                                      segment::simulate_segment: timeline (T_L, T_C, radar
//!                                      scans, /tf, labels) → lidar / camera / radar models →
//!                                      latency::DelayModel (arrival, drops) → logs::LogWriter
//! dataset::simulate_dataset: one segment per file, in parallel, resumable (dataset.toml)
//! ```
//!
//! Modules:
//! - [`config`]: the run config (`configs/sim/*.toml`): world, rig, latency profile, segments,
//!   seed; every key checked, every default filled in (`--print-config`);
//! - [`world`]: the procedural city and its agents: `world::roads` (grid, cross-section,
//!   ground surface), `world::clutter` (buildings, poles, trees, parked cars),
//!   `world::spawn` (ego and agents on lanes and sidewalks), `world::path` (lines and arcs
//!   by arc length), `world::traffic` (IDM car following, signals, yielding),
//!   `world::bodies` (shapes made of parts that fill their label boxes), `world::noise`
//!   (stateless texture noise), `world::config` (every knob and its validation);
//! - [`scene`]: what the sensors query at any instant: objects of solid parts on sampled
//!   trajectories, ray casts, poses;
//! - [`sensors`]: the sensor models, each a pure function of world, config, mount, capture time
//!   and RNG: [`sensors::lidar`] (each azimuth column at its own instant),
//!   [`sensors::camera`] with `sensors::raster` (rolling shutter, z-buffered bands, JPEG),
//!   [`sensors::radar`] (scattering centres, RCS / SNR, ambiguous Doppler, clutter, ghosts);
//!   [`sensors::demo`] is a fixed street for the sensor benchmarks and pictures;
//! - [`latency`]: capture → arrival delays per sensor (processing, transport, spikes, drops),
//!   the source of the staleness patterns of the paper's Figure 2;
//! - [`segment`]: the timeline of one segment (DESIGN.md, paper §2.1) and the log it writes, in
//!   arrival order;
//! - [`dataset`]: a directory of segments plus the resolved config; refuses to mix configs;
//! - `num` (crate-private): angle wrapping and integer floors shared by all of the above.
//!
//! Determinism: every random draw comes from a generator seeded by (segment seed, stream,
//! sensor, event), so a config and seed give the same log bytes whatever the thread count.

pub mod config;
pub mod dataset;
pub mod latency;
mod num;
pub mod scene;
pub mod segment;
pub mod sensors;
pub mod world;
