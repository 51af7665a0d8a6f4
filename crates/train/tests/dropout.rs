//! Burn's own random ops (here `Dropout`) replay exactly on resume, because the trainer seeds the
//! model's devices from `(seed, step)` before every step.
//!
//! A separate test binary (own process) with a single test: Burn's device seed is global, so
//! other trainer tests seeding it concurrently would make the draws here race.

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Gradients;
use stalefusion_train::metrics::{self, METRICS_FILE};
use stalefusion_train::{
    GradGroup, LrScheduleConfig, StepInfo, StepLoss, TrainError, TrainTask, Trainer, TrainerConfig,
    split_by_path,
};

#[derive(Module, Debug)]
struct Net {
    first: Linear,
    dropout: Dropout,
    second: Linear,
}

struct Task {
    device: Device,
}

impl TrainTask for Task {
    type Model = Net;

    fn loss(&mut self, model: &Net, info: StepInfo) -> Result<StepLoss, TrainError> {
        let x = Tensor::<2>::ones([8, 16], &self.device).mul_scalar(info.step as f32 + 1.0);
        let h = model.dropout.forward(model.first.forward(x));
        let total = model.second.forward(h).square().mean();
        Ok(StepLoss {
            total,
            terms: Vec::new(),
        })
    }

    fn param_groups(&self, model: &Net, grads: Gradients) -> Vec<GradGroup> {
        split_by_path(model, grads, &[("all", 1.0, "")])
    }

    fn batch_size(&self) -> usize {
        8
    }
}

fn net(device: &Device) -> Net {
    Net {
        first: LinearConfig::new(16, 32).init(device),
        dropout: DropoutConfig::new(0.5).init(),
        second: LinearConfig::new(32, 1).init(device),
    }
}

fn weights<M: Module>(model: &M) -> Vec<Vec<u32>> {
    struct Collect(Vec<Vec<u32>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let values = param.val().into_data().try_to_vec::<f32>().unwrap();
            self.0.push(values.into_iter().map(f32::to_bits).collect());
        }
    }
    let mut c = Collect(Vec::new());
    model.visit(&mut c);
    c.0
}

#[test]
fn dropout_masks_replay_on_resume_and_depend_on_the_seed() {
    let device = Device::flex().autodiff();
    // Lazily initialized: the trainer initializes it from the config seed, shared by the clones.
    let start = net(&device);
    let mut config = TrainerConfig::new(8);
    config.checkpoint_every = 3;
    config.optim.schedule = LrScheduleConfig::constant(1e-3);
    let trainer = |config: &TrainerConfig| Trainer::new(config.clone()).show_progress(false);
    let task = || Task {
        device: device.clone(),
    };

    let full_dir = tempfile::tempdir().unwrap();
    let full = trainer(&config)
        .run(&mut task(), start.clone(), full_dir.path())
        .unwrap();

    let split_dir = tempfile::tempdir().unwrap();
    trainer(&config)
        .kill_after(5)
        .run(&mut task(), start.clone(), split_dir.path())
        .unwrap();
    let resumed = trainer(&config)
        .resume(true)
        .run(&mut task(), net(&device), split_dir.path())
        .unwrap();
    assert_eq!(resumed.summary.start_step, 3);
    let losses = |dir: &std::path::Path| -> Vec<f64> {
        metrics::read(&dir.join(METRICS_FILE))
            .unwrap()
            .iter()
            .map(|r| r.loss)
            .collect()
    };
    assert_eq!(losses(full_dir.path()), losses(split_dir.path()));
    assert_eq!(weights(&full.model), weights(&resumed.model));

    // Another seed draws other masks, so the dropout is really random.
    config.seed = 1;
    let other_dir = tempfile::tempdir().unwrap();
    let other = trainer(&config)
        .run(&mut task(), start, other_dir.path())
        .unwrap();
    assert_ne!(weights(&full.model), weights(&other.model));
}
