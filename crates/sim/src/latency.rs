//! The latency model: how long each message takes from capture to arrival at the perception
//! computer (processing + transport), with occasional spikes and drops. A message's log
//! `log_time` is its capture time plus the delay drawn here, so data assembled by arrival time
//! shows the staleness patterns of the paper's Figure 2.

use rand::{Rng, RngExt};
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use stalefusion_geom::Nanos;

/// Delay distribution of one modality: `base + |N(0, jitter)|`, plus with probability
/// `spike_probability` an extra delay uniform in `[spike_min_ms, spike_max_ms]`; with
/// probability `drop_probability` the message never arrives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DelayModel {
    /// Fixed processing + transport delay, milliseconds.
    pub base_ms: f64,
    /// Standard deviation of the (half-normal) jitter on top of the base, milliseconds.
    pub jitter_ms: f64,
    /// Probability of a latency spike per message.
    pub spike_probability: f64,
    /// Smallest extra delay of a spike, milliseconds.
    pub spike_min_ms: f64,
    /// Largest extra delay of a spike, milliseconds.
    pub spike_max_ms: f64,
    /// Probability a message is lost.
    pub drop_probability: f64,
}

impl Default for DelayModel {
    fn default() -> Self {
        Self {
            base_ms: 20.0,
            jitter_ms: 3.0,
            spike_probability: 0.0,
            spike_min_ms: 80.0,
            spike_max_ms: 150.0,
            drop_probability: 0.0,
        }
    }
}

impl DelayModel {
    /// Draws the delay of one message in nanoseconds, `None` if the message is dropped.
    pub fn sample(&self, rng: &mut impl Rng) -> Option<Nanos> {
        if self.drop_probability > 0.0 && rng.random_bool(self.drop_probability.min(1.0)) {
            return None;
        }
        let mut ms = self.base_ms;
        if self.jitter_ms > 0.0 {
            let n = Normal::new(0.0, self.jitter_ms).ok()?;
            ms += n.sample(rng).abs();
        }
        if self.spike_probability > 0.0 && rng.random_bool(self.spike_probability.min(1.0)) {
            ms += rng.random_range(self.spike_min_ms..=self.spike_max_ms.max(self.spike_min_ms));
        }
        Some((ms.max(0.0) * 1e6).round() as Nanos)
    }

    fn validate(&self, path: &str) -> Result<(), String> {
        let probs = [
            ("spike_probability", self.spike_probability),
            ("drop_probability", self.drop_probability),
        ];
        for (name, p) in probs {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{path}.{name} must be in [0, 1], got {p}"));
            }
        }
        let times = [
            ("base_ms", self.base_ms),
            ("jitter_ms", self.jitter_ms),
            ("spike_min_ms", self.spike_min_ms),
            ("spike_max_ms", self.spike_max_ms),
        ];
        for (name, v) in times {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!(
                    "{path}.{name} must be a finite value >= 0, got {v}"
                ));
            }
        }
        if self.spike_max_ms < self.spike_min_ms {
            return Err(format!("{path}.spike_max_ms must be >= spike_min_ms"));
        }
        Ok(())
    }
}

/// A named latency profile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatencyProfile {
    /// Every message arrives the instant it is captured (log_time = capture time).
    Ideal,
    /// A healthy vehicle: small delays, rare spikes.
    Nominal,
    /// A loaded computer in a busy scene (the paper's stress test): frequent spikes of about
    /// one frame on cameras and LiDAR, some drops.
    Busy,
}

/// Per-modality delays. `profile` sets the defaults; any modality given explicitly overrides
/// the profile's values for that modality.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyConfig {
    /// The base profile.
    #[serde(default = "default_profile")]
    pub profile: LatencyProfile,
    /// LiDAR sweeps (override).
    #[serde(default)]
    pub lidar: Option<DelayModel>,
    /// Camera frames (override).
    #[serde(default)]
    pub camera: Option<DelayModel>,
    /// Radar scans (override).
    #[serde(default)]
    pub radar: Option<DelayModel>,
    /// Ego poses on `/tf` (override).
    #[serde(default)]
    pub pose: Option<DelayModel>,
}

fn default_profile() -> LatencyProfile {
    LatencyProfile::Nominal
}

impl Default for LatencyConfig {
    fn default() -> Self {
        Self {
            profile: default_profile(),
            lidar: None,
            camera: None,
            radar: None,
            pose: None,
        }
    }
}

/// The modality a message belongs to, for its delay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Modality {
    /// LiDAR sweep.
    Lidar,
    /// Camera frame.
    Camera,
    /// Radar scan.
    Radar,
    /// Ego pose.
    Pose,
}

impl LatencyConfig {
    /// The delay model in force for a modality.
    pub fn model(&self, modality: Modality) -> DelayModel {
        let explicit = match modality {
            Modality::Lidar => self.lidar,
            Modality::Camera => self.camera,
            Modality::Radar => self.radar,
            Modality::Pose => self.pose,
        };
        explicit.unwrap_or_else(|| profile_model(self.profile, modality))
    }

    /// Checks every probability and duration.
    pub fn validate(&self) -> Result<(), String> {
        for (name, m) in [
            ("lidar", Modality::Lidar),
            ("camera", Modality::Camera),
            ("radar", Modality::Radar),
            ("pose", Modality::Pose),
        ] {
            self.model(m).validate(&format!("latency.{name}"))?;
        }
        Ok(())
    }
}

/// The delays of a built-in profile. LiDAR processing waits for the end of the sweep and
/// packs it, cameras encode and ship a JPEG, radars send small packets.
pub fn profile_model(profile: LatencyProfile, modality: Modality) -> DelayModel {
    let m = |base_ms, jitter_ms, spike_probability, drop_probability| DelayModel {
        base_ms,
        jitter_ms,
        spike_probability,
        spike_min_ms: 80.0,
        spike_max_ms: 140.0,
        drop_probability,
    };
    match (profile, modality) {
        (LatencyProfile::Ideal, _) => m(0.0, 0.0, 0.0, 0.0),
        (LatencyProfile::Nominal, Modality::Lidar) => m(35.0, 4.0, 0.005, 0.001),
        (LatencyProfile::Nominal, Modality::Camera) => m(25.0, 4.0, 0.01, 0.002),
        (LatencyProfile::Nominal, Modality::Radar) => m(12.0, 3.0, 0.005, 0.002),
        (LatencyProfile::Nominal, Modality::Pose) => m(2.0, 0.5, 0.0, 0.0),
        (LatencyProfile::Busy, Modality::Lidar) => m(45.0, 8.0, 0.06, 0.01),
        (LatencyProfile::Busy, Modality::Camera) => m(35.0, 10.0, 0.12, 0.01),
        (LatencyProfile::Busy, Modality::Radar) => m(20.0, 6.0, 0.05, 0.02),
        (LatencyProfile::Busy, Modality::Pose) => m(3.0, 1.0, 0.0, 0.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn ideal_profile_has_no_delay() {
        let cfg = LatencyConfig {
            profile: LatencyProfile::Ideal,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for m in [
            Modality::Lidar,
            Modality::Camera,
            Modality::Radar,
            Modality::Pose,
        ] {
            assert_eq!(cfg.model(m).sample(&mut rng), Some(0));
        }
    }

    #[test]
    fn spike_and_drop_rates_match_configuration() {
        let model = DelayModel {
            base_ms: 10.0,
            jitter_ms: 0.0,
            spike_probability: 0.2,
            spike_min_ms: 100.0,
            spike_max_ms: 100.0,
            drop_probability: 0.1,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 20_000;
        let (mut drops, mut spikes) = (0, 0);
        for _ in 0..n {
            match model.sample(&mut rng) {
                None => drops += 1,
                Some(110_000_000) => spikes += 1,
                Some(d) => assert_eq!(d, 10_000_000),
            }
        }
        // Binomial tolerances (about 5 sigma).
        assert!(
            (drops as f64 / n as f64 - 0.1).abs() < 0.011,
            "drops {drops}"
        );
        let spike_rate = spikes as f64 / (n - drops) as f64;
        assert!((spike_rate - 0.2).abs() < 0.015, "spikes {spike_rate}");
    }

    #[test]
    fn overrides_replace_profile_and_validation_names_the_field() {
        let cfg = LatencyConfig {
            camera: Some(DelayModel {
                drop_probability: 1.5,
                ..Default::default()
            }),
            ..Default::default()
        };
        let err = cfg.validate().unwrap_err();
        assert!(err.contains("latency.camera.drop_probability"), "{err}");
        assert_eq!(
            cfg.model(Modality::Lidar),
            profile_model(LatencyProfile::Nominal, Modality::Lidar)
        );
    }
}
