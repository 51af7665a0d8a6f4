//! The GPU path (build with `--features wgpu`; on a machine without a GPU, Mesa's software
//! Vulkan driver serves as the adapter: `STALEFUSION_TEST_DEVICE=wgpu:cpu`): the tiny model's
//! forward pass equals the CPU backend's with the same weights, and one training step runs.
#![cfg(feature = "wgpu")]

use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use stalefusion_data::{Dataset, SampleConfig, to_tensors};
use stalefusion_detector::{ForwardOptions, InputLayout, ModelConfig, io};
use stalefusion_run::model::device;
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

#[test]
fn tiny_forward_matches_flex_and_a_training_step_runs() {
    let name = std::env::var("STALEFUSION_TEST_DEVICE").unwrap_or_else(|_| "wgpu".into());
    let gpu = device(&name).expect("device");
    let dir = tempfile::tempdir().expect("tempdir");
    let mut sim = SimConfig {
        duration_s: 1.0,
        segments: 1,
        seed: 4,
        ..SimConfig::default()
    };
    sim.rig.cameras.retain(|c| c.name == "front");
    let path = dir.path().join("s.mcap");
    simulate_segment(&sim, 0, &path, &|_| {}).expect("simulate");
    let ds = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    let samples = vec![
        ds.sample_at(3, 0, 0).expect("sample"),
        ds.sample_at(5, 0, 0).expect("sample"),
    ];
    let layout = InputLayout::from_sample_config(
        &SampleConfig::default(),
        (
            samples[0].image.width as usize,
            samples[0].image.height as usize,
        ),
    );
    let cfg = ModelConfig::preset_or_file("tiny")
        .expect("preset")
        .resolve(&layout)
        .expect("resolve");
    let cpu = Device::flex();
    cpu.seed(1);
    let reference = cfg.init(&cpu);
    let bytes = io::to_bytes(&reference).expect("weights");
    let on_gpu = io::load_bytes(cfg.init(&gpu), bytes, std::path::Path::new("<memory>"))
        .expect("load on the GPU");
    let logits = |m: &stalefusion_detector::Detector, d: &Device| -> Vec<f32> {
        let batch = to_tensors(&samples, d).expect("batch");
        m.forward(&batch, &ForwardOptions::default())
            .expect("forward")
            .last()
            .logits
            .clone()
            .into_data()
            .convert::<f32>()
            .try_to_vec()
            .expect("f32")
    };
    let (a, b) = (logits(&reference, &cpu), logits(&on_gpu, &gpu));
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-2,
        "largest logit difference flex vs {name}: {worst}"
    );

    let train = gpu.clone().autodiff();
    let model = cfg.init(&train);
    let batch = to_tensors(&samples, &train).expect("batch");
    let losses = model
        .loss(&batch, &cfg.criterion(), &cfg.modality_dropout(), 1)
        .expect("loss");
    let value: f32 = losses.total.clone().into_scalar();
    assert!(value.is_finite() && value > 0.0, "loss {value}");
    let grads = GradientsParams::from_grads(losses.total.backward(), &model);
    let model = AdamWConfig::new().init().step(1e-3, model, grads);
    let again: f32 = model
        .loss(&batch, &cfg.criterion(), &cfg.modality_dropout(), 1)
        .expect("loss")
        .total
        .into_scalar();
    assert!(again.is_finite(), "loss after a step {again}");
}
