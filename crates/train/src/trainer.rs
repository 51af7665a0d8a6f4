//! The training loop: loss → backward → parameter groups → global-norm clipping → one AdamW
//! step per group, with metrics, checkpoints, resume and a divergence guard.
//!
//! **Determinism.** Every random choice is a pure function of `(seed, step)`: the task draws its
//! batch (and augmentation, dropout masks it makes itself) from [`StepInfo::rng`], and before
//! each step the trainer seeds the model's devices with [`StepInfo::backend_seed`] for Burn's own
//! random ops. Together with bit-exact checkpoints (see [`crate::checkpoint`]) a run killed and
//! resumed gives exactly the losses and final weights of an uninterrupted run on the same
//! backend. (Burn's device seed is global per backend: two runs training in parallel threads of
//! one process and using Burn's random ops would disturb each other.)

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Bool, Gradients, Int, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use stalefusion_config::seed::splitmix64;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::checkpoint::{self, CheckpointState, FORMAT_VERSION};
use crate::error::TrainError;
use crate::metrics::{MetricsLog, MetricsRecord};
use crate::optim::{GradGroup, GroupOptimizers, OptimConfig};
use crate::progress::{self, Progress};

/// What the trainer trains: the detector implements this.
pub trait TrainTask {
    /// The model (on an autodiff device, parameters requiring gradients).
    type Model: Module + 'static;

    /// The loss of the batch of step `info.step`. The task must build the batch
    /// deterministically from `info` (e.g. [`StepInfo::rng`]), so a resumed run sees the same
    /// data as an uninterrupted one.
    fn loss(&mut self, model: &Self::Model, info: StepInfo) -> Result<StepLoss, TrainError>;

    /// Splits the step's gradients into parameter groups, each stepped at `lr · lr_factor`
    /// (e.g. with [`crate::optim::split_by_path`]). Group names must be stable across steps
    /// and runs; a parameter must be in at most one group.
    fn param_groups(&self, model: &Self::Model, grads: Gradients) -> Vec<GradGroup>;

    /// Samples per step (for samples/s).
    fn batch_size(&self) -> usize;

    /// Anything else that determines the results (the task's data and model config, e.g. its
    /// serialized config); a resumed run refuses a checkpoint written with another fingerprint.
    fn fingerprint(&self) -> String {
        String::new()
    }
}

/// The loss of one step.
#[derive(Debug)]
pub struct StepLoss {
    /// The scalar (shape `[1]`) that is differentiated.
    pub total: Tensor<1>,
    /// Named terms for the metrics log (`("giou", 0.31)` …), in any order.
    pub terms: Vec<(String, f32)>,
}

/// Which step is being computed, and the run's seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepInfo {
    /// 0-based index of the optimizer step (= completed steps before it).
    pub step: u64,
    /// Total steps of the run.
    pub total_steps: u64,
    /// The run's seed ([`TrainerConfig::seed`]).
    pub seed: u64,
}

/// Stream reserved for [`StepInfo::backend_seed`].
const BACKEND_STREAM: u64 = u64::MAX;

impl StepInfo {
    /// A seed for random stream `stream` of this step (e.g. 0 = batch choice, 1 = augmentation),
    /// a pure function of `(seed, step, stream)`.
    pub fn seed_for(&self, stream: u64) -> u64 {
        splitmix64(splitmix64(splitmix64(self.seed) ^ self.step) ^ stream)
    }

    /// A generator for random stream `stream` of this step.
    pub fn rng(&self, stream: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(self.seed_for(stream))
    }

    /// The seed the trainer gives the model's devices before this step (Burn's random ops).
    pub fn backend_seed(&self) -> u64 {
        self.seed_for(BACKEND_STREAM)
    }
}

/// The training run's settings (the `[train]` table).
///
/// ```toml
/// steps = 20000
/// checkpoint_every = 1000
/// log_every = 10
/// keep_last = 3
/// seed = 7
/// [optim]
/// grad_clip_norm = 0.1
/// [optim.schedule]
/// lr = 1e-4
/// kind = { type = "step", milestones = [18000] }
/// ```
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerConfig {
    /// Total optimizer steps.
    pub steps: u64,
    /// Write a checkpoint every this many steps (and after the last).
    #[serde(default = "default_checkpoint_every")]
    pub checkpoint_every: u64,
    /// Write a metrics line every this many steps (and after the last).
    #[serde(default = "default_log_every")]
    pub log_every: u64,
    /// Checkpoints kept (the newest is always kept).
    #[serde(default = "default_keep_last")]
    pub keep_last: usize,
    /// Seed of every random choice of the run.
    #[serde(default)]
    pub seed: u64,
    /// A loss above `explode_factor` × the running median of recent losses stops the run.
    #[serde(default = "default_explode_factor")]
    pub explode_factor: f64,
    /// Number of recent losses in the running median (also kept in checkpoints).
    #[serde(default = "default_median_window")]
    pub median_window: usize,
    /// Optimizer and schedule.
    #[serde(default)]
    pub optim: OptimConfig,
}

fn default_checkpoint_every() -> u64 {
    1000
}
fn default_log_every() -> u64 {
    1
}
fn default_keep_last() -> usize {
    3
}
fn default_explode_factor() -> f64 {
    1e4
}
fn default_median_window() -> usize {
    100
}

impl TrainerConfig {
    /// A config of `steps` steps with defaults elsewhere.
    pub fn new(steps: u64) -> Self {
        Self {
            steps,
            checkpoint_every: default_checkpoint_every(),
            log_every: default_log_every(),
            keep_last: default_keep_last(),
            seed: 0,
            explode_factor: default_explode_factor(),
            median_window: default_median_window(),
            optim: OptimConfig::default(),
        }
    }

    /// Checks the values; the message names the offending key.
    pub fn validate(&self) -> Result<(), String> {
        if self.steps == 0 {
            return Err("steps must be >= 1".into());
        }
        if self.checkpoint_every == 0 {
            return Err("checkpoint_every must be >= 1".into());
        }
        if self.log_every == 0 {
            return Err("log_every must be >= 1".into());
        }
        if !(self.explode_factor.is_finite() && self.explode_factor > 1.0) {
            return Err(format!(
                "explode_factor must be finite and > 1, got {}",
                self.explode_factor
            ));
        }
        if self.median_window == 0 {
            return Err("median_window must be >= 1".into());
        }
        self.optim
            .validate()
            .map_err(|message| format!("optim.{message}"))
    }
}

/// Hash (FNV-1a 64 over canonical JSON, hex) of everything that determines a run's results:
/// `steps`, `seed`, `explode_factor`, `median_window`, `optim` and the task's fingerprint.
/// Logging and checkpoint settings are left out: they may change on resume.
pub fn config_hash(config: &TrainerConfig, fingerprint: &str) -> String {
    #[derive(Serialize)]
    struct Key<'a> {
        steps: u64,
        seed: u64,
        explode_factor: f64,
        median_window: usize,
        optim: &'a OptimConfig,
        fingerprint: &'a str,
    }
    let key = Key {
        steps: config.steps,
        seed: config.seed,
        explode_factor: config.explode_factor,
        median_window: config.median_window,
        optim: &config.optim,
        fingerprint,
    };
    let json = serde_json::to_string(&key).expect("config serializes");
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for byte in json.bytes() {
        hash ^= u64::from(byte);
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{hash:016x}")
}

/// A finished (or deliberately stopped) run.
#[derive(Debug)]
pub struct TrainOutput<M> {
    /// The trained model.
    pub model: M,
    /// What happened.
    pub summary: TrainSummary,
}

/// What a [`Trainer::run`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    /// Completed steps when this invocation began (the resumed checkpoint's step, or 0).
    pub start_step: u64,
    /// Completed steps when it ended.
    pub end_step: u64,
    /// Total steps of the run.
    pub total_steps: u64,
    /// Loss of the last step taken, if any.
    pub final_loss: Option<f64>,
    /// The checkpoint this invocation resumed from.
    pub resumed_from: Option<PathBuf>,
    /// The newest checkpoint when it ended.
    pub last_checkpoint: Option<PathBuf>,
    /// Seconds of training over all invocations.
    pub wall_s: f64,
}

/// Runs a [`TrainTask`] under a [`TrainerConfig`].
#[derive(Clone, Debug)]
pub struct Trainer {
    config: TrainerConfig,
    resume: bool,
    kill_after: Option<u64>,
    show_progress: bool,
}

impl Trainer {
    /// A fresh run (no resume, progress bar where [`progress::should_show`]).
    pub fn new(config: TrainerConfig) -> Self {
        Self {
            config,
            resume: false,
            kill_after: None,
            show_progress: true,
        }
    }

    /// Resume from the run directory's newest checkpoint. Without one the run starts fresh
    /// (with a message on stderr).
    pub fn resume(mut self, resume: bool) -> Self {
        self.resume = resume;
        self
    }

    /// Stop after `steps` completed steps as a kill would: no checkpoint beyond the regular
    /// ones is written (for tests of resume, and to split a run across invocations).
    pub fn kill_after(mut self, steps: u64) -> Self {
        self.kill_after = Some(steps);
        self
    }

    /// Draw the progress bar (only where [`progress::should_show`] anyway).
    pub fn show_progress(mut self, show: bool) -> Self {
        self.show_progress = show;
        self
    }

    /// The config.
    pub fn config(&self) -> &TrainerConfig {
        &self.config
    }

    /// Trains `model` in run directory `out`.
    ///
    /// Fresh: `out` must hold no checkpoint ([`TrainError::RunExists`]); `metrics.jsonl` is
    /// started anew; parameters Burn has not initialized yet are initialized from the config
    /// seed ([`initialize_params`]). Resuming: `model` only supplies structure and device; weights, optimizer
    /// state, loss history and step come from the newest checkpoint, and metrics lines after it
    /// are dropped. A NaN/infinite loss, or one above `explode_factor` × the running median,
    /// stops the run with [`TrainError::Diverged`] before the optimizer step, leaving the
    /// checkpoints as they were.
    pub fn run<T: TrainTask>(
        &self,
        task: &mut T,
        model: T::Model,
        out: &Path,
    ) -> Result<TrainOutput<T::Model>, TrainError> {
        let config = &self.config;
        config.validate().map_err(TrainError::Config)?;
        std::fs::create_dir_all(out).map_err(|e| TrainError::io("cannot create", out, e))?;
        let hash = config_hash(config, &task.fingerprint());

        let Start {
            mut model,
            mut optimizers,
            step: start,
            mut history,
            wall_s: wall_before,
            resumed_from,
            mut metrics,
        } = self.start(model, out, &hash)?;
        checkpoint::remove_incomplete(out)?;

        let end = self
            .kill_after
            .map_or(config.steps, |k| k.min(config.steps))
            .max(start);
        let bar = Progress::new(
            start,
            config.steps,
            self.show_progress && progress::should_show(),
        );
        let began = Instant::now();
        let mut last_log = (Instant::now(), start);
        let mut last_checkpoint = resumed_from.clone();
        let mut final_loss = None;
        let batch = task.batch_size() as f64;

        for step in start..end {
            let info = StepInfo {
                step,
                total_steps: config.steps,
                seed: config.seed,
            };
            for device in model.devices() {
                device.seed(info.backend_seed());
            }
            let lr = config.optim.schedule.lr_at(step, config.steps);

            let StepLoss { total, terms } = task.loss(&model, info)?;
            let loss = f64::from(total.clone().into_scalar::<f32>());
            check_loss(step, loss, &history, config.explode_factor)?;
            let grads = total.backward();
            let mut groups = task.param_groups(&model, grads);
            let grad_norm = optimizers.clip(&model, &mut groups);
            if !grad_norm.is_finite() {
                return Err(TrainError::NonFiniteGradient {
                    step,
                    norm: grad_norm,
                });
            }
            model = optimizers.step(model, lr, groups);

            let done = step + 1;
            final_loss = Some(loss);
            history.push_back(loss);
            while history.len() > config.median_window {
                history.pop_front();
            }
            let wall_s = wall_before + began.elapsed().as_secs_f64();
            let samples_per_s = {
                let secs = last_log.0.elapsed().as_secs_f64().max(1e-9);
                batch * (done - last_log.1) as f64 / secs
            };
            if done % config.log_every == 0 || done == config.steps {
                metrics.append(&MetricsRecord {
                    step: done,
                    lr,
                    loss,
                    terms: terms
                        .iter()
                        .map(|(name, value)| (name.clone(), f64::from(*value)))
                        .collect::<BTreeMap<_, _>>(),
                    grad_norm,
                    samples_per_s,
                    wall_s,
                })?;
                last_log = (Instant::now(), done);
            }
            bar.update(done, loss, samples_per_s);

            if done % config.checkpoint_every == 0 || done == config.steps {
                let state = CheckpointState {
                    format: FORMAT_VERSION,
                    step: done,
                    total_steps: config.steps,
                    seed: config.seed,
                    config_hash: hash.clone(),
                    loss_history: history.iter().copied().collect(),
                    wall_s,
                    groups: optimizers.names().map(str::to_string).collect(),
                };
                let dir = checkpoint::save(out, &state, &model, &optimizers)?;
                checkpoint::prune(out, config.keep_last)?;
                last_checkpoint = Some(dir);
            }
        }
        bar.finish();

        Ok(TrainOutput {
            model,
            summary: TrainSummary {
                start_step: start,
                end_step: end,
                total_steps: config.steps,
                final_loss,
                resumed_from,
                last_checkpoint,
                wall_s: wall_before + began.elapsed().as_secs_f64(),
            },
        })
    }

    /// Where a run starts: from the newest checkpoint in `out` when resuming (the config hash
    /// must match), else fresh (parameters initialized from the seed, a new metrics log); a
    /// checkpoint in `out` without `resume` is [`TrainError::RunExists`].
    fn start<M: Module + 'static>(
        &self,
        model: M,
        out: &Path,
        hash: &str,
    ) -> Result<Start<M>, TrainError> {
        let config = &self.config;
        match (self.resume, checkpoint::latest(out)) {
            (true, Some(dir)) => {
                let state = checkpoint::load_state(&dir)?;
                if state.config_hash != hash {
                    return Err(TrainError::Checkpoint {
                        path: dir,
                        message: format!(
                            "written with config hash {} but this run has {hash}: steps, \
                             seed, explode_factor, median_window, optim and the task's \
                             fingerprint must not change on resume",
                            state.config_hash
                        ),
                    });
                }
                Ok(Start {
                    model: checkpoint::load_model(&dir, model)?,
                    optimizers: checkpoint::load_optimizers(&dir, &state, &config.optim)?,
                    metrics: MetricsLog::resume(out, state.step)?,
                    history: state.loss_history.iter().copied().collect(),
                    step: state.step,
                    wall_s: state.wall_s,
                    resumed_from: Some(dir),
                })
            }
            (resume, None) => {
                initialize_params(&model, config.seed);
                if resume {
                    eprintln!(
                        "stalefusion-train: no checkpoint in {}; starting a fresh run",
                        out.display()
                    );
                }
                Ok(Start {
                    model,
                    optimizers: GroupOptimizers::new(&config.optim),
                    step: 0,
                    history: VecDeque::new(),
                    wall_s: 0.0,
                    resumed_from: None,
                    metrics: MetricsLog::create(out)?,
                })
            }
            (false, Some(_)) => Err(TrainError::RunExists {
                path: out.to_path_buf(),
            }),
        }
    }
}

/// The state a run starts from (see [`Trainer::start`]).
struct Start<M> {
    model: M,
    optimizers: GroupOptimizers,
    /// Steps already done.
    step: u64,
    /// The recent losses of the divergence guard.
    history: VecDeque<f64>,
    /// Training wall time before this start, seconds.
    wall_s: f64,
    resumed_from: Option<PathBuf>,
    metrics: MetricsLog,
}

/// Initializes the lazily initialized parameters of `model` (Burn draws a parameter's initial
/// values on first use) with the devices seeded from `seed`, so a fresh run's initial weights
/// come from the config seed and lazy initialization does not consume the first step's random
/// stream. Clones share Burn's lazy state, so they see the same values. Parameters already
/// initialized are untouched.
pub fn initialize_params<M: Module>(model: &M, seed: u64) {
    /// Counts uninitialized parameters, or (`init`) initializes them.
    struct Init {
        init: bool,
        lazy: usize,
    }
    impl Init {
        fn param<T: burn::module::ParameterValue>(&mut self, param: &Param<T>) {
            if !param.is_initialized() {
                self.lazy += 1;
                if self.init {
                    let _ = param.val();
                }
            }
        }
    }
    impl ModuleVisitor for Init {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.param(param);
        }
        fn visit_int<const D: usize>(&mut self, param: &Param<Tensor<D, Int>>) {
            self.param(param);
        }
        fn visit_bool<const D: usize>(&mut self, param: &Param<Tensor<D, Bool>>) {
            self.param(param);
        }
    }
    let mut count = Init {
        init: false,
        lazy: 0,
    };
    model.visit(&mut count);
    if count.lazy == 0 {
        return;
    }
    for device in model.devices() {
        device.seed(splitmix64(splitmix64(seed) ^ INIT_STREAM));
    }
    model.visit(&mut Init {
        init: true,
        lazy: 0,
    });
}

/// Stream mixed into the seed for [`initialize_params`].
const INIT_STREAM: u64 = 0x1A17_1A17_1A17_1A17;

/// The divergence guard: NaN / infinite, or above `factor` × the median of `history` (when
/// that median is positive).
fn check_loss(
    step: u64,
    loss: f64,
    history: &VecDeque<f64>,
    factor: f64,
) -> Result<(), TrainError> {
    if !loss.is_finite() {
        return Err(TrainError::Diverged { step, loss });
    }
    if let Some(median) = median(history)
        && median > 0.0
        && loss > factor * median
    {
        return Err(TrainError::Diverged { step, loss });
    }
    Ok(())
}

fn median(values: &VecDeque<f64>) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut sorted: Vec<f64> = values.iter().copied().collect();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    Some(if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_seeds_are_pure_and_distinct() {
        let a = StepInfo {
            step: 3,
            total_steps: 10,
            seed: 7,
        };
        assert_eq!(a.seed_for(0), a.seed_for(0));
        assert_ne!(a.seed_for(0), a.seed_for(1));
        assert_ne!(a.seed_for(0), StepInfo { step: 4, ..a }.seed_for(0));
        assert_ne!(a.seed_for(0), StepInfo { seed: 8, ..a }.seed_for(0));
        assert_ne!(a.backend_seed(), a.seed_for(0));
    }

    #[test]
    fn guard_catches_nan_inf_and_explosions() {
        let h: VecDeque<f64> = [1.0, 2.0, 100.0].into_iter().collect();
        assert_eq!(median(&h), Some(2.0));
        assert!(check_loss(0, 1.0, &VecDeque::new(), 1e4).is_ok());
        assert!(check_loss(0, 1e30, &VecDeque::new(), 1e4).is_ok());
        assert!(check_loss(5, 19_999.0, &h, 1e4).is_ok());
        assert!(matches!(
            check_loss(5, 20_001.0, &h, 1e4),
            Err(TrainError::Diverged { step: 5, .. })
        ));
        assert!(matches!(
            check_loss(6, f64::NAN, &h, 1e4),
            Err(TrainError::Diverged { step: 6, .. })
        ));
        assert!(check_loss(6, f64::INFINITY, &h, 1e4).is_err());
    }

    #[test]
    fn config_hash_ignores_logging_but_not_optim() {
        let a = TrainerConfig::new(10);
        let mut b = a.clone();
        b.log_every = 5;
        b.checkpoint_every = 3;
        b.keep_last = 1;
        assert_eq!(config_hash(&a, ""), config_hash(&b, ""));
        b.optim.weight_decay = 0.0;
        assert_ne!(config_hash(&a, ""), config_hash(&b, ""));
        assert_ne!(config_hash(&a, ""), config_hash(&a, "model=tiny"));
    }

    #[test]
    fn trainer_config_toml() {
        let text = "steps = 10\nseed = 3\n[optim]\nbackbone_lr_factor = 0.5\n\
                    [optim.schedule]\nlr = 0.01\n";
        let c: TrainerConfig = stalefusion_config::from_str(text, Path::new("train.toml")).unwrap();
        assert_eq!(c.steps, 10);
        assert_eq!(c.optim.backbone_lr_factor, 0.5);
        assert_eq!(c.optim.schedule.lr, 0.01);
        assert!(c.validate().is_ok());
        let e = stalefusion_config::from_str::<TrainerConfig>(
            "steps = 10\n[optim]\nbeta = [0.9, 0.99]\n",
            Path::new("train.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("optim.beta") && e.contains("line 3"), "{e}");
        let bad = TrainerConfig {
            log_every: 0,
            ..TrainerConfig::new(3)
        };
        assert!(bad.validate().unwrap_err().contains("log_every"));
    }
}
