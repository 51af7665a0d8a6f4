//! The trainer on a toy problem: a two-layer linear regression (`first` → `second`) on seeded
//! synthetic data, with `first` and `second` as parameter groups of different lr factors.

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::Gradients;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use stalefusion_train::checkpoint::{self, CHECKPOINTS_DIR};
use stalefusion_train::metrics::{self, METRICS_FILE};
use stalefusion_train::{
    GradGroup, LrScheduleConfig, StepInfo, StepLoss, TrainError, TrainTask, Trainer, TrainerConfig,
    split_by_path,
};
use std::path::Path;

const D_IN: usize = 4;
const D_HIDDEN: usize = 8;
const D_OUT: usize = 2;
const BATCH: usize = 16;

#[derive(Module, Debug)]
struct Toy {
    first: Linear,
    second: Linear,
}

impl Toy {
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.second.forward(self.first.forward(x))
    }
}

fn uniform<const D: usize>(
    shape: [usize; D],
    scale: f32,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Tensor<D> {
    let n = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn linear(d_in: usize, d_out: usize, rng: &mut ChaCha8Rng, device: &Device) -> Linear {
    let k = (1.0 / d_in as f32).sqrt();
    Linear {
        weight: Param::from_tensor(uniform([d_in, d_out], k, rng, device)),
        bias: Some(Param::from_tensor(uniform([d_out], k, rng, device))),
    }
}

/// A seeded toy model on the training device.
fn toy(seed: u64) -> Toy {
    let device = Device::flex().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Toy {
        first: linear(D_IN, D_HIDDEN, &mut rng, &device),
        second: linear(D_HIDDEN, D_OUT, &mut rng, &device),
    }
}

/// Regression onto a fixed random affine map; the batch of step `s` comes from `(seed, s)`.
struct ToyTask {
    device: Device,
    teacher_w: Tensor<2>,
    teacher_b: Tensor<1>,
    first_factor: f64,
    /// Multiply the loss of this (0-based) step by this factor (NaN, 1e9 …).
    poison: Option<(u64, f32)>,
}

impl ToyTask {
    fn new(first_factor: f64) -> Self {
        let device = Device::flex().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        Self {
            teacher_w: uniform([D_IN, D_OUT], 1.0, &mut rng, &device),
            teacher_b: uniform([D_OUT], 1.0, &mut rng, &device),
            device,
            first_factor,
            poison: None,
        }
    }
}

impl TrainTask for ToyTask {
    type Model = Toy;

    fn loss(&mut self, model: &Toy, info: StepInfo) -> Result<StepLoss, TrainError> {
        let mut rng = info.rng(0);
        let x = uniform([BATCH, D_IN], 1.0, &mut rng, &self.device);
        let y = x.clone().matmul(self.teacher_w.clone()) + self.teacher_b.clone().unsqueeze();
        let err = model.forward(x) - y;
        let mse = err.clone().square().mean();
        let l1 = err.abs().mean().into_scalar::<f32>();
        let total = match self.poison {
            Some((step, factor)) if step == info.step => mse.mul_scalar(factor),
            _ => mse,
        };
        let mse_value = total.clone().into_scalar::<f32>();
        Ok(StepLoss {
            total,
            terms: vec![("mse".into(), mse_value), ("l1".into(), l1)],
        })
    }

    fn param_groups(&self, model: &Toy, grads: Gradients) -> Vec<GradGroup> {
        split_by_path(
            model,
            grads,
            &[
                ("first", self.first_factor, "first"),
                ("second", 1.0, "second"),
            ],
        )
    }

    fn batch_size(&self) -> usize {
        BATCH
    }
}

fn config(steps: u64, checkpoint_every: u64) -> TrainerConfig {
    let mut c = TrainerConfig::new(steps);
    c.checkpoint_every = checkpoint_every;
    c.seed = 7;
    c.keep_last = 2;
    c.optim.schedule = LrScheduleConfig::constant(0.02);
    c.optim.grad_clip_norm = Some(5.0);
    c
}

/// Every float parameter as (path, bit patterns).
fn weights<M: Module>(model: &M) -> Vec<(String, Vec<u32>)> {
    struct Collect {
        path: Vec<String>,
        out: Vec<(String, Vec<u32>)>,
    }
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let values = param.val().into_data().try_to_vec::<f32>().unwrap();
            self.out.push((
                self.path.join("."),
                values.into_iter().map(f32::to_bits).collect(),
            ));
        }
    }
    let mut c = Collect {
        path: Vec::new(),
        out: Vec::new(),
    };
    model.visit(&mut c);
    c.out
}

fn quiet(config: TrainerConfig) -> Trainer {
    Trainer::new(config).show_progress(false)
}

#[test]
fn loss_falls_by_more_than_90_percent() {
    let out = tempfile::tempdir().unwrap();
    let mut task = ToyTask::new(0.5);
    let mut c = config(150, 1000);
    c.log_every = 1;
    let result = quiet(c).run(&mut task, toy(1), out.path()).unwrap();
    let lines = metrics::read(&out.path().join(METRICS_FILE)).unwrap();
    assert_eq!(lines.len(), 150);
    let first = lines[0].loss;
    let last = lines.iter().rev().take(5).map(|r| r.loss).sum::<f64>() / 5.0;
    eprintln!("loss {first} → {last} (mean of the last 5 steps)");
    assert!(last < 0.1 * first, "loss {first} → {last}");
    assert_eq!(result.summary.end_step, 150);
    assert_eq!(
        result.summary.last_checkpoint,
        Some(checkpoint::checkpoint_dir(out.path(), 150))
    );
    assert!(lines[0].terms.contains_key("mse") && lines[0].terms.contains_key("l1"));
}

#[test]
fn killed_and_resumed_run_equals_an_uninterrupted_one() {
    let full_dir = tempfile::tempdir().unwrap();
    let split_dir = tempfile::tempdir().unwrap();
    let c = config(10, 4);

    let full = quiet(c.clone())
        .run(&mut ToyTask::new(0.1), toy(1), full_dir.path())
        .unwrap();

    // "Kill" after 6 steps: the newest checkpoint is step 4, metrics has lines 1..=6.
    let killed = quiet(c.clone())
        .kill_after(6)
        .run(&mut ToyTask::new(0.1), toy(1), split_dir.path())
        .unwrap();
    assert_eq!(killed.summary.end_step, 6);
    assert_eq!(
        checkpoint::latest(split_dir.path()),
        Some(checkpoint::checkpoint_dir(split_dir.path(), 4))
    );
    let metrics_path = split_dir.path().join(METRICS_FILE);
    assert_eq!(metrics::read(&metrics_path).unwrap().len(), 6);

    // Resume with a differently initialized model: the weights must come from the checkpoint.
    let resumed = quiet(c)
        .resume(true)
        .run(&mut ToyTask::new(0.1), toy(12345), split_dir.path())
        .unwrap();
    assert_eq!(resumed.summary.start_step, 4);
    assert_eq!(resumed.summary.end_step, 10);

    assert_eq!(weights(&full.model), weights(&resumed.model));
    assert_eq!(full.summary.final_loss, resumed.summary.final_loss);

    let a = metrics::read(&full_dir.path().join(METRICS_FILE)).unwrap();
    let b = metrics::read(&metrics_path).unwrap();
    assert_eq!(a.len(), 10);
    assert_eq!(b.len(), 10);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            (x.step, x.lr, x.loss, &x.terms, x.grad_norm),
            (y.step, y.lr, y.loss, &y.terms, y.grad_norm)
        );
    }

    // The final checkpoints hold the same weights, and loading one reproduces them.
    let loaded =
        checkpoint::load_model(&checkpoint::checkpoint_dir(split_dir.path(), 10), toy(5)).unwrap();
    assert_eq!(weights(&loaded), weights(&full.model));
    // keep_last = 2.
    let steps: Vec<u64> = checkpoint::list(split_dir.path())
        .unwrap()
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(steps, [8, 10]);
}

#[test]
fn nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint() {
    let out = tempfile::tempdir().unwrap();
    let mut task = ToyTask::new(0.1);
    task.poison = Some((5, f32::NAN));
    let e = quiet(config(10, 2))
        .run(&mut task, toy(1), out.path())
        .unwrap_err();
    assert!(
        matches!(e, TrainError::Diverged { step: 5, loss } if loss.is_nan()),
        "{e}"
    );
    assert!(e.to_string().contains("step 5"), "{e}");
    // Steps 0..=4 completed: checkpoints 2 and 4; nothing written for the diverged step.
    assert_eq!(
        checkpoint::latest(out.path()),
        Some(checkpoint::checkpoint_dir(out.path(), 4))
    );
    let lines = metrics::read(&out.path().join(METRICS_FILE)).unwrap();
    assert_eq!(lines.last().unwrap().step, 5);
}

#[test]
fn exploding_loss_stops_the_run() {
    let out = tempfile::tempdir().unwrap();
    let mut task = ToyTask::new(0.1);
    task.poison = Some((3, 1e6));
    let e = quiet(config(10, 2))
        .run(&mut task, toy(1), out.path())
        .unwrap_err();
    assert!(matches!(e, TrainError::Diverged { step: 3, .. }), "{e}");
    assert_eq!(
        checkpoint::latest(out.path()),
        Some(checkpoint::checkpoint_dir(out.path(), 2))
    );
}

#[test]
fn a_group_with_lr_factor_zero_does_not_move() {
    let out = tempfile::tempdir().unwrap();
    let start = toy(1);
    let before = weights(&start);
    let result = quiet(config(5, 100))
        .run(&mut ToyTask::new(0.0), start, out.path())
        .unwrap();
    let after = weights(&result.model);
    for ((path, a), (_, b)) in before.iter().zip(&after) {
        if path.starts_with("first.") {
            assert_eq!(a, b, "{path} moved");
        } else {
            assert_ne!(a, b, "{path} did not move");
        }
    }
    // The frozen group still has optimizer state (its moments advance).
    let dir = checkpoint::checkpoint_dir(out.path(), 5);
    assert!(checkpoint::optimizer_file(&dir, "first").is_file());
    assert!(checkpoint::optimizer_file(&dir, "second").is_file());
}

#[test]
fn lr_factor_scales_the_update() {
    // One step with plain lr: AdamW's first update is ≈ lr · sign(g) per element, so the
    // `first` group (factor 0.25) moves a quarter as far as with factor 1.
    let step = |factor: f64| {
        let out = tempfile::tempdir().unwrap();
        let mut c = config(1, 100);
        c.optim.weight_decay = 0.0;
        c.optim.grad_clip_norm = None;
        let start = toy(1);
        let before = weights(&start);
        let after = weights(
            &quiet(c)
                .run(&mut ToyTask::new(factor), start, out.path())
                .unwrap()
                .model,
        );
        let (a, b) = (&before[0].1, &after[0].1);
        a.iter()
            .zip(b)
            .map(|(x, y)| (f32::from_bits(*y) - f32::from_bits(*x)).abs() as f64)
            .sum::<f64>()
    };
    let full = step(1.0);
    let quarter = step(0.25);
    assert!(full > 0.0);
    assert!((quarter / full - 0.25).abs() < 1e-3, "{quarter} / {full}");
}

#[test]
fn fresh_run_refuses_a_directory_with_checkpoints_and_resume_without_one_starts_fresh() {
    let out = tempfile::tempdir().unwrap();
    let resumed = quiet(config(3, 2))
        .resume(true)
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap();
    assert_eq!(resumed.summary.start_step, 0);
    assert_eq!(resumed.summary.resumed_from, None);
    let e = quiet(config(3, 2))
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap_err();
    assert!(matches!(e, TrainError::RunExists { .. }), "{e}");
    assert!(e.to_string().contains(&out.path().display().to_string()));
    // Resuming a finished run does nothing.
    let again = quiet(config(3, 2))
        .resume(true)
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap();
    assert_eq!((again.summary.start_step, again.summary.end_step), (3, 3));
}

#[test]
fn resume_with_a_changed_config_is_an_error() {
    let out = tempfile::tempdir().unwrap();
    quiet(config(4, 2))
        .kill_after(2)
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap();
    let mut c = config(4, 2);
    c.optim.weight_decay = 0.5;
    let e = quiet(c)
        .resume(true)
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap_err();
    assert!(matches!(e, TrainError::Checkpoint { .. }), "{e}");
    assert!(e.to_string().contains("step_00000002"), "{e}");
}

#[test]
fn an_incomplete_tmp_checkpoint_is_ignored_on_resume() {
    let out = tempfile::tempdir().unwrap();
    let c = config(6, 2);
    quiet(c.clone())
        .kill_after(3)
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap();
    // A checkpoint whose writing was killed: a `.tmp.` dir with only part of its files.
    let tmp = out.path().join(CHECKPOINTS_DIR).join(".tmp.step_00000004");
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::write(tmp.join("model.bpk"), b"partial").unwrap();
    assert_eq!(
        checkpoint::latest(out.path()),
        Some(checkpoint::checkpoint_dir(out.path(), 2))
    );
    let resumed = quiet(c)
        .resume(true)
        .run(&mut ToyTask::new(0.1), toy(1), out.path())
        .unwrap();
    assert_eq!(resumed.summary.start_step, 2);
    assert!(!tmp.exists());
}

#[test]
fn optim_toml_with_an_unknown_key_names_file_key_and_line() {
    let text = "weight_decay = 1e-4\nbetas = [0.9, 0.999]\nmomentum = 0.9\n";
    let e = stalefusion_config::from_str::<stalefusion_train::OptimConfig>(
        text,
        Path::new("configs/optim.toml"),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("configs/optim.toml") && e.contains("momentum") && e.contains("line 3"),
        "{e}"
    );
}
