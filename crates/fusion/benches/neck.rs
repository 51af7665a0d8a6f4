//! The fusion neck on Flex at the `small` preset's shapes (batch 4, stride-8 grid 24 x 48;
//! LiDAR 32, radar 16 and camera 64 / 128 / 256 channels at strides 8 / 16 / 32; 64 fused and
//! 64 output channels).
//!
//! The dynamic fusion's batch norm + ReLU, Burn's composed ops against the fused op
//! (`stalefusion_kernels::norm_act`):
//! - `dynamic_bn_relu_train/*`: the batch norm + ReLU alone on the 3x3 convolution's
//!   `[4, 64, 24, 48]` output, forward + backward under `Autodiff<Flex>`, loss `Σ out·w`;
//! - `dynamic_bn_relu_infer/*`: the same in inference (running statistics), on a fresh
//!   tensor (the fused op works in place);
//! - `dynamic_fusion_train/*`: the whole `DynamicFusion` forward + backward;
//! - `dynamic_fusion_infer/*`: the whole `DynamicFusion` in inference.
//!
//! The whole neck (dynamic fusion + FPN), with the convolutions on Burn's path (`composed`)
//! and on the project's (`fused`):
//! - `neck_train/*`: forward + backward under `Autodiff<Flex>` on detached inputs (as `bench
//!   model` times the part: only the neck's own graph runs backward), loss `Σ_s Σ p_s·w_s`;
//! - `neck_infer/*`: the forward alone in plain Flex.
//!
//! `cargo bench -p stalefusion-fusion --bench neck`

use std::hint::black_box;
use std::time::Duration;

use burn::nn::BatchNormConfig;
use burn::prelude::*;
use burn::tensor::Distribution;
use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use stalefusion_fusion::{CameraFeatures, DynamicFusionConfig, FusionInputs, FusionNeckConfig};
use stalefusion_kernels::conv::{ConvPath, set_conv_path};
use stalefusion_kernels::norm_act::{
    Activation, NormActPath, batch_norm_act_composed, batch_norm_act_fused, set_norm_act_path,
};

const B: usize = 4;
const H: usize = 24;
const W: usize = 48;
/// LiDAR, radar and camera channels.
const INPUTS: [usize; 3] = [32, 16, 64];
const OUT: usize = 64;
/// Camera channels at strides 8, 16 and 32.
const CAMERA: [usize; 3] = [64, 128, 256];

type Op = fn(&burn::nn::BatchNorm, Tensor<4>, Activation) -> Tensor<4>;

const PATHS: [(&str, NormActPath); 2] = [
    ("composed", NormActPath::Composed),
    ("fused", NormActPath::Fused),
];

fn new_group<'a>(
    c: &'a mut Criterion,
    name: &str,
) -> criterion::BenchmarkGroup<'a, criterion::measurement::WallTime> {
    let mut group = c.benchmark_group(name);
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    group
}

fn random(shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
}

fn inputs(device: &Device) -> [Tensor<4>; 3] {
    INPUTS.map(|c| random([B, c, H, W], device))
}

fn bn_relu_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "dynamic_bn_relu_train");
    let shape = [B, OUT, H, W];
    let x = random(shape, &device);
    let w = random(shape, &device);
    let ops: [(&str, Op); 2] = [
        ("composed", batch_norm_act_composed::<4>),
        ("fused", batch_norm_act_fused::<4>),
    ];
    for (name, op) in ops {
        let norm = BatchNormConfig::new(OUT).init(&device);
        group.bench_function(BenchmarkId::new(name, "4x64x24x48"), |bench| {
            bench.iter(|| {
                let x = x.clone().require_grad();
                let grads = (op(&norm, x.clone(), Activation::Relu) * w.clone())
                    .sum()
                    .backward();
                black_box((x.grad(&grads), norm.gamma.val().grad(&grads)))
            })
        });
    }
    group.finish();
}

fn bn_relu_infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "dynamic_bn_relu_infer");
    let x = random([B, OUT, H, W], &device).into_data();
    let norm = BatchNormConfig::new(OUT).init(&device);
    let ops: [(&str, Op); 2] = [
        ("composed", batch_norm_act_composed::<4>),
        ("fused", batch_norm_act_fused::<4>),
    ];
    for (name, op) in ops {
        // A fresh, uniquely owned tensor per iteration, as the convolution's output is (the
        // fused op then works in place); making it is not timed.
        group.bench_function(BenchmarkId::new(name, "4x64x24x48"), |bench| {
            bench.iter_batched(
                || Tensor::<4>::from_data(x.clone(), &device),
                |x| black_box(op(&norm, x, Activation::Relu)),
                BatchSize::LargeInput,
            )
        });
    }
    group.finish();
}

fn module_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "dynamic_fusion_train");
    let [l, r, cam] = INPUTS;
    let model = DynamicFusionConfig::new(l, r, cam, OUT).init(&device);
    let x = inputs(&device);
    let w = random([B, OUT, H, W], &device);
    for (name, path) in PATHS {
        group.bench_function(BenchmarkId::new(name, "small"), |bench| {
            set_norm_act_path(path);
            bench.iter(|| {
                let [l, r, c] = x.clone();
                black_box((model.forward(l, r, c) * w.clone()).sum().backward())
            })
        });
    }
    set_norm_act_path(NormActPath::Fused);
    group.finish();
}

fn module_infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "dynamic_fusion_infer");
    let [l, r, cam] = INPUTS;
    let model = DynamicFusionConfig::new(l, r, cam, OUT).init(&device);
    let x = inputs(&device);
    for (name, path) in PATHS {
        group.bench_function(BenchmarkId::new(name, "small"), |bench| {
            set_norm_act_path(path);
            bench.iter(|| {
                let [l, r, c] = x.clone();
                black_box(model.forward(l, r, c).into_data())
            })
        });
    }
    set_norm_act_path(NormActPath::Fused);
    group.finish();
}

const CONV_PATHS: [(&str, ConvPath); 2] =
    [("composed", ConvPath::Composed), ("fused", ConvPath::Fused)];

fn neck_inputs(device: &Device) -> FusionInputs {
    let level = |c: usize, s: usize| random([B, c, H / s, W / s], device);
    FusionInputs {
        lidar: level(INPUTS[0], 1),
        radar: level(INPUTS[1], 1),
        camera: CameraFeatures {
            s8: level(CAMERA[0], 1),
            s16: level(CAMERA[1], 2),
            s32: level(CAMERA[2], 4),
        },
    }
}

fn neck_config() -> FusionNeckConfig {
    FusionNeckConfig::new(INPUTS[0], INPUTS[1], CAMERA, OUT, OUT)
}

fn neck_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "neck_train");
    let neck = neck_config().init(&device);
    let x = neck_inputs(&device);
    let w = [1, 2, 4].map(|s| random([B, OUT, H / s, W / s], &device));
    for (name, path) in CONV_PATHS {
        group.bench_function(BenchmarkId::new(name, "small"), |bench| {
            set_conv_path(path);
            bench.iter(|| {
                let f = neck.forward(x.clone());
                let loss = (f.s8 * w[0].clone()).sum()
                    + (f.s16 * w[1].clone()).sum()
                    + (f.s32 * w[2].clone()).sum();
                black_box(loss.backward())
            })
        });
    }
    set_conv_path(ConvPath::Fused);
    group.finish();
}

fn neck_infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "neck_infer");
    let neck = neck_config().init(&device);
    let x = neck_inputs(&device);
    for (name, path) in CONV_PATHS {
        group.bench_function(BenchmarkId::new(name, "small"), |bench| {
            set_conv_path(path);
            bench.iter(|| {
                let f = neck.forward(x.clone());
                black_box((f.s8.into_data(), f.s16.into_data(), f.s32.into_data()))
            })
        });
    }
    set_conv_path(ConvPath::Fused);
    group.finish();
}

criterion_group!(
    benches,
    bn_relu_train,
    bn_relu_infer,
    module_train,
    module_infer,
    neck_train,
    neck_infer
);
criterion_main!(benches);
