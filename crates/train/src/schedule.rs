//! Learning-rate schedules: a base rate, an optional linear warmup, and a decay (constant,
//! cosine, or step). Like detectron2's `WarmupParamScheduler`, the decay is a function of the
//! step over the whole run and the warmup multiplies it:
//! `lr(s) = lr · warmup(s) · decay(s)`, with `s` the 0-based index of the optimizer step.

use serde::{Deserialize, Serialize};

/// A learning-rate schedule.
///
/// ```toml
/// lr = 1e-4
/// warmup_steps = 100
/// warmup_start_factor = 0.001
/// kind = { type = "step", milestones = [11000], gamma = 0.1 }
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LrScheduleConfig {
    /// Base learning rate (DINO: 1e-4).
    #[serde(default = "default_lr")]
    pub lr: f64,
    /// Steps of linear warmup; 0 disables it.
    #[serde(default)]
    pub warmup_steps: u64,
    /// Warmup factor at step 0, rising linearly to 1 at `warmup_steps` (0 starts from zero, so
    /// the first step does not move the weights).
    #[serde(default = "default_warmup_start_factor")]
    pub warmup_start_factor: f64,
    /// The decay after (and under) the warmup.
    #[serde(default)]
    pub kind: ScheduleKind,
}

/// How the learning rate decays over the run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ScheduleKind {
    /// No decay.
    #[default]
    Constant,
    /// Half-cosine from 1 at step 0 to `min_factor` at the last step:
    /// `min + (1 - min) · (1 + cos(π s / total)) / 2`.
    Cosine {
        /// Factor reached at the end of the run.
        #[serde(default)]
        min_factor: f64,
    },
    /// Multiply by `gamma` at each milestone step (`s >= milestone`).
    Step {
        /// Steps (0-based, ascending) at which the rate drops.
        milestones: Vec<u64>,
        /// Factor applied at each milestone (DINO: 0.1).
        #[serde(default = "default_gamma")]
        gamma: f64,
    },
}

fn default_lr() -> f64 {
    1e-4
}

fn default_warmup_start_factor() -> f64 {
    0.001
}

fn default_gamma() -> f64 {
    0.1
}

impl Default for LrScheduleConfig {
    fn default() -> Self {
        Self {
            lr: default_lr(),
            warmup_steps: 0,
            warmup_start_factor: default_warmup_start_factor(),
            kind: ScheduleKind::Constant,
        }
    }
}

impl LrScheduleConfig {
    /// A constant schedule at `lr` without warmup.
    pub fn constant(lr: f64) -> Self {
        Self {
            lr,
            ..Self::default()
        }
    }

    /// Checks the values; the message names the offending key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return Err(format!("lr must be finite and >= 0, got {}", self.lr));
        }
        if !(0.0..=1.0).contains(&self.warmup_start_factor) {
            return Err(format!(
                "warmup_start_factor must be in [0, 1], got {}",
                self.warmup_start_factor
            ));
        }
        match &self.kind {
            ScheduleKind::Constant => {}
            ScheduleKind::Cosine { min_factor } => {
                if !(0.0..=1.0).contains(min_factor) {
                    return Err(format!(
                        "kind.min_factor must be in [0, 1], got {min_factor}"
                    ));
                }
            }
            ScheduleKind::Step { milestones, gamma } => {
                if milestones.windows(2).any(|w| w[0] >= w[1]) {
                    return Err(format!(
                        "kind.milestones must be strictly ascending, got {milestones:?}"
                    ));
                }
                if !(gamma.is_finite() && *gamma >= 0.0) {
                    return Err(format!("kind.gamma must be finite and >= 0, got {gamma}"));
                }
            }
        }
        Ok(())
    }

    /// The learning rate of the 0-based optimizer step `step` in a run of `total_steps`.
    pub fn lr_at(&self, step: u64, total_steps: u64) -> f64 {
        self.lr * self.warmup_factor(step) * self.decay_factor(step, total_steps)
    }

    fn warmup_factor(&self, step: u64) -> f64 {
        if step >= self.warmup_steps {
            return 1.0;
        }
        let alpha = step as f64 / self.warmup_steps as f64;
        self.warmup_start_factor + (1.0 - self.warmup_start_factor) * alpha
    }

    fn decay_factor(&self, step: u64, total_steps: u64) -> f64 {
        match &self.kind {
            ScheduleKind::Constant => 1.0,
            ScheduleKind::Cosine { min_factor } => {
                let t = (step as f64 / total_steps.max(1) as f64).min(1.0);
                min_factor + (1.0 - min_factor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
            ScheduleKind::Step { milestones, gamma } => {
                let passed = milestones.iter().filter(|&&m| step >= m).count();
                gamma.powi(passed as i32)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * b.abs().max(1.0)
    }

    #[test]
    fn constant_is_constant() {
        let s = LrScheduleConfig::constant(0.5);
        assert_eq!(s.lr_at(0, 10), 0.5);
        assert_eq!(s.lr_at(9, 10), 0.5);
        assert_eq!(s.lr_at(100, 10), 0.5);
    }

    #[test]
    fn warmup_from_zero_and_from_a_factor() {
        let mut s = LrScheduleConfig {
            lr: 1.0,
            warmup_steps: 4,
            warmup_start_factor: 0.0,
            kind: ScheduleKind::Constant,
        };
        let lrs: Vec<f64> = (0..6).map(|i| s.lr_at(i, 100)).collect();
        assert_eq!(lrs, [0.0, 0.25, 0.5, 0.75, 1.0, 1.0]);
        s.warmup_start_factor = 0.2;
        let lrs: Vec<f64> = (0..5).map(|i| s.lr_at(i, 100)).collect();
        for (got, want) in lrs.iter().zip([0.2, 0.4, 0.6, 0.8, 1.0]) {
            assert!(close(*got, want), "{lrs:?}");
        }
    }

    #[test]
    fn cosine_known_values() {
        let s = LrScheduleConfig {
            lr: 2.0,
            warmup_steps: 0,
            warmup_start_factor: 1.0,
            kind: ScheduleKind::Cosine { min_factor: 0.1 },
        };
        assert!(close(s.lr_at(0, 100), 2.0));
        // Half-way: (1 + cos(π/2)) / 2 = 0.5 → 0.1 + 0.9 · 0.5 = 0.55.
        assert!(close(s.lr_at(50, 100), 1.1));
        // A quarter: (1 + cos(π/4)) / 2 = 0.853553…
        let q = 0.1 + 0.9 * 0.5 * (1.0 + std::f64::consts::FRAC_1_SQRT_2);
        assert!(close(s.lr_at(25, 100), 2.0 * q));
        assert!(close(s.lr_at(100, 100), 0.2));
        assert!(close(s.lr_at(150, 100), 0.2));
    }

    #[test]
    fn step_known_values_with_warmup() {
        let s = LrScheduleConfig {
            lr: 1.0,
            warmup_steps: 2,
            warmup_start_factor: 0.5,
            kind: ScheduleKind::Step {
                milestones: vec![5, 8],
                gamma: 0.1,
            },
        };
        let lrs: Vec<f64> = (0..10).map(|i| s.lr_at(i, 10)).collect();
        let want = [0.5, 0.75, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 0.01, 0.01];
        for (got, want) in lrs.iter().zip(want) {
            assert!(close(*got, want), "{lrs:?}");
        }
    }

    #[test]
    fn parses_toml_and_rejects_unknown_keys() {
        let text = "lr = 2e-4\nwarmup_steps = 10\n\
                    kind = { type = \"step\", milestones = [100, 200] }\n";
        let s: LrScheduleConfig = stalefusion_config::from_str(text, Path::new("s.toml")).unwrap();
        assert_eq!(s.lr, 2e-4);
        assert_eq!(
            s.kind,
            ScheduleKind::Step {
                milestones: vec![100, 200],
                gamma: 0.1
            }
        );
        let s: LrScheduleConfig =
            stalefusion_config::from_str("[kind]\ntype = \"cosine\"\n", Path::new("s.toml"))
                .unwrap();
        assert_eq!(s.kind, ScheduleKind::Cosine { min_factor: 0.0 });
        let e = stalefusion_config::from_str::<LrScheduleConfig>(
            "lr = 1.0\nwarmup = 3\n",
            Path::new("s.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("s.toml") && e.contains("warmup"), "{e}");
        let e = stalefusion_config::from_str::<LrScheduleConfig>(
            "[kind]\ntype = \"cosine\"\nmin = 0.1\n",
            Path::new("s.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("min"), "{e}");
    }

    #[test]
    fn validate_names_the_key() {
        let mut s = LrScheduleConfig::constant(1.0);
        assert!(s.validate().is_ok());
        s.kind = ScheduleKind::Step {
            milestones: vec![5, 3],
            gamma: 0.1,
        };
        assert!(s.validate().unwrap_err().contains("milestones"));
        s.kind = ScheduleKind::Cosine { min_factor: 2.0 };
        assert!(s.validate().unwrap_err().contains("min_factor"));
    }
}
