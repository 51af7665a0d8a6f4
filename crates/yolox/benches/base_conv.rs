//! `BaseConv`'s batch norm + SiLU on Flex: the composed Burn ops against the fused op
//! (`stalefusion_yolox::fused`), alone and inside the YOLOX backbone of the `small` preset.
//!
//! - `bn_silu_infer/*`: inference (running statistics) on a fresh convolution output;
//! - `base_conv_infer/*`: a whole 1x1 `BaseConv` in inference, also with the batch norm folded
//!   into the convolution (`W·γ/σ`, bias `β − μ·γ/σ`) followed by Burn's SiLU;
//! - `bn_silu_train/*`: training forward + backward (batch statistics, gradients of the
//!   input, `γ` and `β`) under `Autodiff<Flex>`, loss `Σ out·w` (`loss-only`: the loss and
//!   its backward alone, included in the others);
//! - `backbone_*`: the `small` preset's backbone (YOLOX-Nano) at its image size, batch 4,
//!   inference and forward + backward; `skip` drops batch norm and SiLU entirely (the
//!   convolutions alone, wrong values) to show what the rest costs;
//! - `backbone_fwd_bwd_conv/*`: the same forward + backward with the convolutions' composed
//!   Burn backward (`composed`) or the fused node of `stalefusion_kernels::conv` (`fused`,
//!   the default), batch norm + SiLU fused in both.
//!
//! `cargo bench -p stalefusion-yolox --bench base_conv`

use std::hint::black_box;
use std::time::Duration;

use burn::module::{Param, RunningState};
use burn::nn::activation::SiLU;
use burn::nn::conv::Conv2dConfig;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use stalefusion_kernels::conv::{ConvPath, set_conv_path};
use stalefusion_yolox::YoloxPreset;
use stalefusion_yolox::fused::{
    NormActPath, batch_norm_silu_composed, batch_norm_silu_fused, set_norm_act_path,
};

/// Conv outputs: the two of the issue (YOLOX-S-like widths) and one of the `small` preset's
/// own backbone (YOLOX-Nano, width 0.25, at 192 x 384 / 4).
const SHAPES: [[usize; 4]; 3] = [[4, 64, 96, 192], [4, 128, 48, 96], [4, 32, 48, 96]];

/// The `small` preset's image, batch 4.
const IMAGE: [usize; 4] = [4, 3, 192, 384];

type Op = fn(&BatchNorm, Tensor<4>) -> Tensor<4>;
const OPS: [(&str, Op); 2] = [
    ("composed", batch_norm_silu_composed::<4>),
    ("fused", batch_norm_silu_fused::<4>),
];

fn identity(_: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    x
}

fn label([b, c, h, w]: [usize; 4]) -> String {
    format!("{b}x{c}x{h}x{w}")
}

/// A batch norm with non-trivial `γ`, `β` and running statistics.
fn norm(c: usize, device: &Device) -> BatchNorm {
    let mut norm = BatchNormConfig::new(c)
        .with_epsilon(1e-3)
        .with_momentum(0.03)
        .init(device);
    let u = |lo, hi| Tensor::random([c], Distribution::Uniform(lo, hi), device);
    norm.gamma = Param::from_tensor(u(0.5, 1.5));
    norm.beta = Param::from_tensor(u(-0.5, 0.5));
    norm.running_mean = RunningState::new(u(-0.5, 0.5));
    norm.running_var = RunningState::new(u(0.5, 2.0));
    norm
}

fn random(shape: [usize; 4], device: &Device) -> TensorData {
    Tensor::<4>::random(shape, Distribution::Normal(0.3, 1.5), device).into_data()
}

fn new_group<'a>(
    c: &'a mut Criterion,
    name: &str,
) -> criterion::BenchmarkGroup<'a, criterion::measurement::WallTime> {
    let mut group = c.benchmark_group(name);
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5));
    group
}

fn bn_silu_infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "bn_silu_infer");
    for shape in SHAPES {
        let norm = norm(shape[1], &device);
        let x = random(shape, &device);
        for (name, op) in OPS {
            // A fresh, uniquely owned tensor per iteration, as a convolution's output is (the
            // fused op then works in place); making it is not timed.
            group.bench_with_input(BenchmarkId::new(name, label(shape)), &x, |b, x| {
                b.iter_batched(
                    || Tensor::<4>::from_data(x.clone(), &device),
                    |x| black_box(op(&norm, x)),
                    BatchSize::LargeInput,
                )
            });
        }
    }
    group.finish();
}

fn base_conv_infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "base_conv_infer");
    for shape in SHAPES {
        let [_, ch, _, _] = shape;
        let conv = Conv2dConfig::new([ch, ch], [1, 1])
            .with_bias(false)
            .init(&device);
        let norm = norm(ch, &device);
        let x = Tensor::<4>::from_data(random(shape, &device), &device);
        for (name, op) in OPS {
            group.bench_function(BenchmarkId::new(name, label(shape)), |b| {
                b.iter(|| black_box(op(&norm, conv.forward(x.clone()))))
            });
        }
        group.bench_function(BenchmarkId::new("folded", label(shape)), |b| {
            b.iter(|| {
                // Folding is redone per call: it is what a forward with trainable weights does.
                let scale =
                    norm.gamma.val() / norm.running_var.value().add_scalar(norm.epsilon).sqrt();
                let bias = norm.beta.val() - norm.running_mean.value() * scale.clone();
                let weight = conv.weight.val() * scale.reshape([ch, 1, 1, 1]);
                let y = burn::tensor::module::conv2d(
                    x.clone(),
                    weight,
                    Some(bias),
                    burn::tensor::ops::ConvOptions::new([1, 1], [0, 0], [1, 1], 1),
                );
                black_box(SiLU::new().forward(y))
            })
        });
    }
    group.finish();
}

fn bn_silu_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "bn_silu_train");
    for shape in SHAPES {
        let x = Tensor::<4>::from_data(random(shape, &device), &device);
        let w = Tensor::<4>::from_data(random(shape, &device), &device);
        // `loss-only`: no op at all, what the loss and its backward cost in the others.
        for (name, op) in OPS.into_iter().chain([("loss-only", identity as Op)]) {
            let norm = norm(shape[1], &device);
            group.bench_function(BenchmarkId::new(name, label(shape)), |b| {
                b.iter(|| {
                    let x = x.clone().require_grad();
                    let out = op(&norm, x.clone());
                    let grads = (out * w.clone()).sum().backward();
                    // Flex is eager: the gradients are computed by now.
                    black_box((
                        x.grad(&grads),
                        norm.gamma.val().grad(&grads),
                        norm.beta.val().grad(&grads),
                    ))
                })
            });
        }
    }
    group.finish();
}

const PATHS: [(&str, NormActPath); 3] = [
    ("composed", NormActPath::Composed),
    ("fused", NormActPath::Fused),
    ("skip", NormActPath::Skip),
];

fn backbone(c: &mut Criterion) {
    let config = YoloxPreset::Nano.config();
    let mut group = new_group(c, "backbone_infer");
    let device = Device::flex();
    let model = config.init(&device);
    let image = Tensor::<4>::random(IMAGE, Distribution::Uniform(0.0, 1.0), &device);
    for (name, path) in PATHS {
        group.bench_function(BenchmarkId::new(name, "nano"), |b| {
            set_norm_act_path(path);
            b.iter(|| black_box(model.forward(image.clone()).s32.into_data()))
        });
    }
    group.finish();

    let mut group = new_group(c, "backbone_fwd_bwd");
    group.measurement_time(Duration::from_secs(20));
    let device = Device::flex().autodiff();
    let model = config.init(&device);
    let image = Tensor::<4>::random(IMAGE, Distribution::Uniform(0.0, 1.0), &device);
    for (name, path) in PATHS {
        group.bench_function(BenchmarkId::new(name, "nano"), |b| {
            set_norm_act_path(path);
            b.iter(|| {
                let out = model.forward(image.clone());
                let loss = out.s8.powi_scalar(2).mean()
                    + out.s16.powi_scalar(2).mean()
                    + out.s32.powi_scalar(2).mean();
                black_box(loss.backward())
            })
        });
    }
    set_norm_act_path(NormActPath::Fused);
    group.finish();
}

fn backbone_conv(c: &mut Criterion) {
    let mut group = new_group(c, "backbone_fwd_bwd_conv");
    group.measurement_time(Duration::from_secs(20));
    let device = Device::flex().autodiff();
    let model = YoloxPreset::Nano.config().init(&device);
    let image = Tensor::<4>::random(IMAGE, Distribution::Uniform(0.0, 1.0), &device);
    set_norm_act_path(NormActPath::Fused);
    for (name, path) in [("composed", ConvPath::Composed), ("fused", ConvPath::Fused)] {
        group.bench_function(BenchmarkId::new(name, "nano"), |b| {
            set_conv_path(path);
            b.iter(|| {
                let out = model.forward(image.clone());
                let loss = out.s8.powi_scalar(2).mean()
                    + out.s16.powi_scalar(2).mean()
                    + out.s32.powi_scalar(2).mean();
                black_box(loss.backward())
            })
        });
    }
    set_conv_path(ConvPath::Fused);
    group.finish();
}

criterion_group!(
    benches,
    bn_silu_infer,
    base_conv_infer,
    bn_silu_train,
    backbone,
    backbone_conv
);
criterion_main!(benches);
