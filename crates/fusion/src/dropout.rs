//! Feature-level sensor-modality dropout (CramNet, Hwang et al. 2022; paper §2.3).

use burn::prelude::*;
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::FusionConfigError;

/// A sensor modality whose backbone output can be dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Modality {
    /// The LiDAR pillar features.
    Lidar,
    /// The radar pillar features.
    Radar,
    /// The camera backbone's features (all strides).
    Camera,
}

impl Modality {
    /// All modalities, in the order dropout draws them.
    pub const ALL: [Modality; 3] = [Modality::Lidar, Modality::Radar, Modality::Camera];

    /// The lower-case name (`lidar`, `radar`, `camera`), as in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Modality::Lidar => "lidar",
            Modality::Radar => "radar",
            Modality::Camera => "camera",
        }
    }
}

impl std::fmt::Display for Modality {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Modality {
    type Err = FusionConfigError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Modality::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| FusionConfigError::UnknownModality(s.to_string()))
    }
}

/// Configuration of [`ModalityDropout`].
#[derive(Config, Debug)]
pub struct ModalityDropoutConfig {
    /// Probability that a training sample loses one modality (paper: 0.2).
    #[config(default = 0.2)]
    pub prob: f64,
}

impl ModalityDropoutConfig {
    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), FusionConfigError> {
        if (0.0..=1.0).contains(&self.prob) {
            Ok(())
        } else {
            Err(FusionConfigError::BadProbability { prob: self.prob })
        }
    }

    /// Builds the dropout.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self) -> ModalityDropout {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        ModalityDropout { prob: self.prob }
    }
}

/// Draws, per training sample, whether one modality is zeroed: with probability `p` one of
/// LiDAR / radar / camera (each `p/3`), otherwise none. The draw is a plain value
/// (`Vec<Option<Modality>>`) taken from an explicit RNG, so it is reproducible and can be
/// supplied directly in tests; apply it with
/// [`FusionInputs::drop_per_sample`](crate::FusionInputs::drop_per_sample).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModalityDropout {
    prob: f64,
}

impl ModalityDropout {
    /// The dropout probability `p`.
    pub fn prob(&self) -> f64 {
        self.prob
    }

    /// One choice per sample of a batch of `batch_size`, drawn from `rng`.
    pub fn sample<R: Rng + ?Sized>(&self, batch_size: usize, rng: &mut R) -> Vec<Option<Modality>> {
        (0..batch_size)
            .map(|_| {
                rng.random_bool(self.prob)
                    .then(|| Modality::ALL[rng.random_range(0..Modality::ALL.len())])
            })
            .collect()
    }

    /// [`sample`](Self::sample) from a fresh ChaCha8 generator seeded with `seed` (e.g. derived
    /// from the run seed and the step).
    pub fn sample_seeded(&self, batch_size: usize, seed: u64) -> Vec<Option<Modality>> {
        self.sample(batch_size, &mut ChaCha8Rng::seed_from_u64(seed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_and_modality_odds_match_the_config() {
        let dropout = ModalityDropoutConfig::new().init();
        let (seeds, batch) = (4000u64, 8usize);
        let n = (seeds as usize * batch) as f64;
        let mut counts = [0usize; 3];
        let mut dropped = 0usize;
        for seed in 0..seeds {
            for choice in dropout.sample_seeded(batch, seed).into_iter().flatten() {
                dropped += 1;
                counts[Modality::ALL.iter().position(|&m| m == choice).unwrap()] += 1;
            }
        }
        // Binomial tolerance: 5 standard deviations.
        let within = |count: usize, p: f64| {
            let sd = (n * p * (1.0 - p)).sqrt();
            (count as f64 - n * p).abs() < 5.0 * sd
        };
        assert!(within(dropped, 0.2), "dropped {dropped} of {n}");
        for (m, &c) in Modality::ALL.iter().zip(&counts) {
            assert!(within(c, 0.2 / 3.0), "{m:?}: {c} of {n}");
        }
    }

    #[test]
    fn sampling_is_reproducible_and_bounded() {
        let dropout = ModalityDropoutConfig::new().init();
        assert_eq!(dropout.sample_seeded(64, 7), dropout.sample_seeded(64, 7));
        assert_ne!(dropout.sample_seeded(64, 7), dropout.sample_seeded(64, 8));
        let never = ModalityDropoutConfig::new().with_prob(0.0).init();
        assert!(never.sample_seeded(100, 1).iter().all(Option::is_none));
        let always = ModalityDropoutConfig::new().with_prob(1.0).init();
        assert!(always.sample_seeded(100, 1).iter().all(Option::is_some));
    }

    #[test]
    fn bad_probability_is_an_error() {
        assert_eq!(
            ModalityDropoutConfig::new().with_prob(1.5).validate(),
            Err(FusionConfigError::BadProbability { prob: 1.5 })
        );
    }

    #[test]
    fn modality_names_round_trip() {
        for m in Modality::ALL {
            assert_eq!(m.to_string().parse::<Modality>(), Ok(m));
        }
        assert_eq!(
            "sonar".parse::<Modality>(),
            Err(FusionConfigError::UnknownModality("sonar".into()))
        );
    }
}
