//! The simulator's run config: one TOML file (`configs/sim/<name>.toml`) describing the world,
//! the sensor rig, the latency profile, the number and length of segments, and the seed.

use crate::latency::LatencyConfig;
use crate::sensors::{CameraConfig, LidarConfig, RadarConfig};
use crate::world::WorldConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The sensors on the vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigConfig {
    /// Spinning LiDARs; the first one is the phase reference for the cameras.
    pub lidars: Vec<LidarConfig>,
    /// Rolling-shutter cameras, phase-locked to the first LiDAR.
    pub cameras: Vec<CameraConfig>,
    /// Radars, free-running at their own rates.
    pub radars: Vec<RadarConfig>,
}

impl Default for RigConfig {
    fn default() -> Self {
        let (lidars, cameras, radars) = crate::sensors::default_rig();
        Self {
            lidars,
            cameras,
            radars,
        }
    }
}

/// A simulated dataset: `segments` logs of `duration_s` seconds each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Master seed: every random choice of every segment flows from it.
    pub seed: u64,
    /// Number of segments (one `.mcap` each).
    pub segments: usize,
    /// Length of each segment, seconds of sensor data.
    pub duration_s: f64,
    /// Labels are written for agents within this distance of the ego, metres.
    pub label_range_m: f64,
    /// The procedural world.
    pub world: WorldConfig,
    /// The sensor rig.
    pub rig: RigConfig,
    /// Processing and transport delays (arrival times).
    pub latency: LatencyConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            segments: 4,
            duration_s: 20.0,
            label_range_m: 150.0,
            world: WorldConfig::default(),
            rig: RigConfig::default(),
            latency: LatencyConfig::default(),
        }
    }
}

impl SimConfig {
    /// Loads a config file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self, stalefusion_config::ConfigError> {
        let cfg: SimConfig = stalefusion_config::load(path)?;
        cfg.validate()
            .map_err(|m| stalefusion_config::value_error(path, m))?;
        Ok(cfg)
    }

    /// Checks values that parse but make no sense, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.duration_s > 0.0 && self.duration_s <= 3600.0) {
            return Err(format!(
                "duration_s must be in (0, 3600], got {}",
                self.duration_s
            ));
        }
        if self.segments == 0 {
            return Err("segments must be at least 1".into());
        }
        if self.rig.lidars.is_empty() {
            return Err(
                "rig.lidars must list at least one LiDAR (the cameras' phase reference)".into(),
            );
        }
        if self.label_range_m.is_nan() || self.label_range_m <= 0.0 {
            return Err(format!(
                "label_range_m must be > 0, got {}",
                self.label_range_m
            ));
        }
        let mut names = std::collections::BTreeSet::new();
        let all = self
            .rig
            .lidars
            .iter()
            .map(|l| ("lidars", &l.name))
            .chain(self.rig.cameras.iter().map(|c| ("cameras", &c.name)))
            .chain(self.rig.radars.iter().map(|r| ("radars", &r.name)));
        for (kind, name) in all {
            if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                return Err(format!(
                    "rig.{kind}: sensor name {name:?} must be non-empty [A-Za-z0-9_]"
                ));
            }
            if !names.insert((kind, name.clone())) {
                return Err(format!("rig.{kind}: sensor name {name:?} is used twice"));
            }
        }
        crate::sensors::validate_rig(&self.rig.lidars, &self.rig.cameras, &self.rig.radars)
            .map_err(|e| format!("rig: {e}"))?;
        self.world.validate().map_err(|e| e.to_string())?;
        self.latency.validate()?;
        Ok(())
    }
}
