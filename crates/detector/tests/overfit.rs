//! The tiny model overfits a fixed batch of two simulated samples (the busiest frame of each of
//! two segments): the loss falls by at least 80 % (mean of the last 50 steps) and the decoded
//! detections find every object with the right class at KITTI's 2D IoU bars (above 0.7 for
//! cars, 0.5 for pedestrians and cyclists, whose boxes are a few pixels wide: at 17 px one
//! pixel of width moves the IoU by about 0.1).
//!
//! The bar is read on a mean, not on the last step: the denoising queries draw fresh noise every
//! step, so one step's loss jumps by ±10 %, and the kernels' instruction sets (AVX-512, AVX2,
//! baseline; `STALEFUSION_ISA`) and Burn's matrix products sum in different orders, which sends
//! 500 steps down slightly different paths on different CPUs.

mod common;

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use stalefusion_data::{IgnoreRule, SampleConfig, to_tensors};
use stalefusion_detector::{InputLayout, ModelConfig};
use stalefusion_geom::Class;

#[test]
fn tiny_model_overfits_two_simulated_samples() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Objects a few pixels tall cannot be boxed to these IoUs at stride 8 by a model this small;
    // they are ignore-flagged here (neither positives nor negatives), as the dataset's ignore
    // rule does below 4 px.
    let sample_cfg = SampleConfig {
        ignore: IgnoreRule {
            min_box_px: 12.0,
            ..IgnoreRule::default()
        },
        ..SampleConfig::default()
    };
    // The busiest sample of each of two segments (two cities): consecutive frames of one
    // segment hold the same objects a few pixels apart, and telling those near-duplicates
    // apart is a test of the summation order of the matrix products, not of learning.
    let segs: Vec<_> = (0..2)
        .map(|i| {
            let dir = dir.path().join(format!("segment_{i}"));
            std::fs::create_dir_all(&dir).expect("dir");
            common::dataset_with(&dir, 11 + i, sample_cfg.clone())
        })
        .collect();
    let ds = &segs[0];
    let samples: Vec<_> = segs
        .iter()
        .flat_map(|ds| common::busiest_samples(ds, 1))
        .collect();
    for s in &samples {
        let boxes: Vec<String> = s
            .targets
            .iter()
            .map(|t| {
                format!(
                    "{:?}{} {:.0}x{:.0}",
                    t.class,
                    if t.ignore { "(ignored)" } else { "" },
                    t.box2.width(),
                    t.box2.height()
                )
            })
            .collect();
        eprintln!("{} {}: {boxes:?}", s.meta.camera, s.meta.t_l);
    }
    let device = Device::flex().autodiff();
    let batch = to_tensors(&samples, &device).expect("batch");

    let mut model_cfg = ModelConfig::preset_or_file("tiny").expect("preset");
    // Dropout is a regularizer; overfitting is about the rest of the model.
    model_cfg.modality_dropout = 0.0;
    let layout = InputLayout::from_sample_config(
        ds.config(),
        (common::WIDTH as usize, common::HEIGHT as usize),
    );
    let cfg = model_cfg.resolve(&layout).expect("resolve");
    let mut model = cfg.init(&device);
    // Burn draws initial weights lazily, on first use, from the device's generator.
    device.seed(7);
    let criterion = cfg.criterion();
    let dropout = cfg.modality_dropout();
    let mut optim = AdamWConfig::new().with_weight_decay(1e-4).init();

    const MAX_STEPS: u64 = 500;
    // The steps the loss bar averages over, and the share of the first loss it must fall below.
    // Measured on an AVX-512 CPU: 0.090 and 0.068 for initial seeds 7 and 8 (the AVX2 kernels
    // give the same bits), every object then found at IoU >= 0.99; at a tenth of the learning
    // rate 0.135, which passes the bar but boxes the pedestrian at IoU 0.61; at a hundredth
    // 0.589, which fails it.
    const TAIL: usize = 50;
    const BAR: f32 = 0.2;
    let mut first = None;
    let mut history = Vec::new();
    for step in 0..MAX_STEPS {
        let losses = model
            .loss(&batch, &criterion, &dropout, step)
            .expect("loss");
        let values = losses.values();
        let value = values.total;
        assert!(value.is_finite(), "loss at step {step} is {value}");
        first.get_or_insert(value);
        history.push(value);
        let grads = GradientsParams::from_grads(losses.total.backward(), &model);
        // Linear warm-up, then cosine decay to a tenth.
        let peak = 3e-3;
        let lr = if step < 20 {
            peak * (step + 1) as f64 / 20.0
        } else {
            let p = (step - 20) as f64 / (MAX_STEPS - 20) as f64;
            peak * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
        };
        if step % 50 == 0 || step + 1 == MAX_STEPS {
            eprintln!("step {step}: loss {value:.3}, lr {lr:.2e}");
            let mut terms = values.terms.clone();
            terms.sort_by(|a, b| b.1.total_cmp(&a.1));
            eprintln!("  largest terms {:?}", &terms[..terms.len().min(8)]);
        }
        model = optim.step(lr, model, grads);
        if step >= 100 && value < 0.05 * first.unwrap_or(f32::INFINITY) {
            break;
        }
    }
    let first = first.unwrap_or(f32::NAN);
    let tail = &history[history.len().saturating_sub(TAIL)..];
    let tail_mean = tail.iter().sum::<f32>() / tail.len() as f32;
    let tail_min = tail.iter().copied().fold(f32::INFINITY, f32::min);
    let steps = history.len();
    eprintln!(
        "loss {first:.3} -> mean {tail_mean:.3} ({:.3} of the first; min {tail_min:.3}) over the \
         last {} of {steps} steps, kernels on {}",
        tail_mean / first,
        tail.len(),
        stalefusion_kernels::isa::active_isa()
    );
    assert!(
        tail_mean <= BAR * first,
        "loss fell only from {first} to a mean of {tail_mean} over the last {} of {steps} steps",
        tail.len()
    );

    // Inference (running batch-norm statistics off; no denoising) on the same batch.
    let eval_model = model.valid();
    let eval_batch = to_tensors(&samples, &Device::flex()).expect("batch");
    let detections = eval_model.detect(&eval_batch, &[], &cfg).expect("detect");
    for (sample, dets) in samples.iter().zip(&detections) {
        let shown: Vec<String> = dets
            .iter()
            .map(|d| {
                let iou = sample
                    .targets
                    .iter()
                    .filter(|t| !t.ignore && t.class == d.class)
                    .map(|t| d.box2.iou(&t.box2))
                    .fold(0.0, f64::max);
                format!("{:?} {:.2} IoU {iou:.2}", d.class, d.score)
            })
            .collect();
        eprintln!(
            "detections {} {}: {shown:?}",
            sample.meta.camera, sample.meta.t_l
        );
        for target in sample.targets.iter().filter(|t| !t.ignore) {
            let best = dets
                .iter()
                .filter(|d| d.class == target.class)
                .map(|d| d.box2.iou(&target.box2))
                .fold(0.0, f64::max);
            let bar = match target.class {
                Class::Car => 0.7,
                Class::Cyc | Class::Ped => 0.5,
            };
            assert!(
                best > bar,
                "{:?} at {:?}: best IoU of a same-class detection {best:.2} (bar {bar}) among {} \
                 detections",
                target.class,
                target.box2,
                dets.len()
            );
        }
    }
}
