//! The whole fusion neck (dynamic fusion + FPN) on Flex at the `small` preset's shapes:
//! batch 4, stride-8 grid 24 x 48; LiDAR 32, radar 16 and camera 64 / 128 / 256 channels at
//! strides 8 / 16 / 32; 64 fused and 64 output channels.
//!
//! - `neck_train/*`: forward + backward under `Autodiff<Flex>` on detached inputs (as `bench
//!   model` times the part: only the neck's own graph runs backward), loss `Σ_s Σ p_s·w_s`;
//! - `neck_infer/*`: the forward alone in plain Flex.
//!
//! Each with the convolutions on Burn's path (`composed`) and on the project's (`fused`).
//!
//! `cargo bench -p stalefusion-fusion --bench neck`

use std::hint::black_box;
use std::time::Duration;

use burn::prelude::*;
use burn::tensor::Distribution;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use stalefusion_fusion::{CameraFeatures, FusionInputs, FusionNeckConfig};
use stalefusion_kernels::conv::{ConvPath, set_conv_path};

const B: usize = 4;
const H: usize = 24;
const W: usize = 48;
const LIDAR: usize = 32;
const RADAR: usize = 16;
const CAMERA: [usize; 3] = [64, 128, 256];
const FUSED: usize = 64;
const OUT: usize = 64;

const PATHS: [(&str, ConvPath); 2] = [("composed", ConvPath::Composed), ("fused", ConvPath::Fused)];

fn random(shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
}

fn inputs(device: &Device) -> FusionInputs {
    let level = |c: usize, s: usize| random([B, c, H / s, W / s], device);
    FusionInputs {
        lidar: level(LIDAR, 1),
        radar: level(RADAR, 1),
        camera: CameraFeatures {
            s8: level(CAMERA[0], 1),
            s16: level(CAMERA[1], 2),
            s32: level(CAMERA[2], 4),
        },
    }
}

fn config() -> FusionNeckConfig {
    FusionNeckConfig::new(LIDAR, RADAR, CAMERA, FUSED, OUT)
}

fn new_group<'a>(
    c: &'a mut Criterion,
    name: &str,
) -> criterion::BenchmarkGroup<'a, criterion::measurement::WallTime> {
    let mut group = c.benchmark_group(name);
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    group
}

fn train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "neck_train");
    let neck = config().init(&device);
    let x = inputs(&device);
    let w = [1, 2, 4].map(|s| random([B, OUT, H / s, W / s], &device));
    for (name, path) in PATHS {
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

fn infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "neck_infer");
    let neck = config().init(&device);
    let x = inputs(&device);
    for (name, path) in PATHS {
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

criterion_group!(benches, train, infer);
criterion_main!(benches);
