//! 2-D convolution forward + backward under `Autodiff<Flex>`: Burn's composed convolution
//! (`Conv2d::forward`, whose backward is Burn's generic one) against the fused node
//! (`stalefusion_kernels::conv::conv2d_fused`), on the convolutions of the `small` preset's
//! image backbone (YOLOX-Nano, width 0.25, image 192 x 384, batch 4) — its stem, its largest
//! depthwise and pointwise ones — and one dense 3x3 stride-2 (YOLOX-Tiny's dark2).
//!
//! Loss `Σ out·w`; gradients of the input (not for the stem, whose input is the image) and
//! the weight. `loss-only` is the loss and its backward alone (with an input gradient),
//! included in the others.
//!
//! `conv_forward/*`: the forward alone of dense convolutions (plain inference): Flex's
//! `conv2d` (`composed`) against the fused path's tiled im2col + GEMM (`fused`).
//!
//! `cargo bench -p stalefusion-kernels --bench conv`
//! (the whole backbone with the switch: `cargo bench -p stalefusion-yolox --bench base_conv`).

use std::hint::black_box;
use std::time::Duration;

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use stalefusion_kernels::conv::{ConvPath, conv2d, conv2d_composed, conv2d_fused, set_conv_path};

/// A benchmarked convolution: name, input, output channels, kernel, stride, groups, and
/// whether the input needs a gradient.
struct Shape {
    name: &'static str,
    x: [usize; 4],
    c_out: usize,
    kernel: usize,
    stride: usize,
    groups: usize,
    input_grad: bool,
}

const fn depthwise(name: &'static str, x: [usize; 4], stride: usize) -> Shape {
    Shape {
        name,
        x,
        c_out: x[1],
        kernel: 3,
        stride,
        groups: x[1],
        input_grad: true,
    }
}

const fn pointwise(name: &'static str, x: [usize; 4], c_out: usize) -> Shape {
    Shape {
        name,
        x,
        c_out,
        kernel: 1,
        stride: 1,
        groups: 1,
        input_grad: true,
    }
}

const SHAPES: [Shape; 10] = [
    depthwise("dw3x3s2", [4, 16, 96, 192], 2),
    depthwise("dw3x3s1", [4, 16, 48, 96], 1),
    depthwise("dw3x3s2", [4, 32, 48, 96], 2),
    depthwise("dw3x3s1", [4, 32, 24, 48], 1),
    pointwise("1x1", [4, 16, 48, 96], 32),
    pointwise("1x1", [4, 32, 48, 96], 16),
    pointwise("1x1", [4, 32, 24, 48], 32),
    pointwise("1x1", [4, 64, 12, 24], 64),
    Shape {
        name: "stem3x3s1",
        x: [4, 12, 96, 192],
        c_out: 16,
        kernel: 3,
        stride: 1,
        groups: 1,
        input_grad: false,
    },
    Shape {
        name: "dense3x3s2",
        x: [4, 24, 96, 192],
        c_out: 48,
        kernel: 3,
        stride: 2,
        groups: 1,
        input_grad: true,
    },
];

type Op = fn(&Conv2d, Tensor<4>) -> Tensor<4>;
const OPS: [(&str, Op); 2] = [("composed", conv2d_composed), ("fused", conv2d_fused)];

fn loss_only(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    // An output of the right shape from a cheap op (no convolution, no weight gradient).
    let [b, _, h, w] = x.dims();
    let (s, c) = (conv.stride[0], conv.weight.dims()[0]);
    x.sum()
        .reshape([1, 1, 1, 1])
        .expand([b, c, h.div_ceil(s), w.div_ceil(s)])
}

fn conv_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = c.benchmark_group("conv_train");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    for shape in SHAPES {
        let p = (shape.kernel - 1) / 2;
        let conv = Conv2dConfig::new([shape.x[1], shape.c_out], [shape.kernel; 2])
            .with_stride([shape.stride; 2])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_groups(shape.groups)
            .with_bias(false)
            .init(&device);
        let x = Tensor::<4>::random(shape.x, Distribution::Normal(0.0, 1.0), &device);
        let out_dims = conv2d_composed(&conv, x.clone()).dims();
        let w = Tensor::<4>::random(out_dims, Distribution::Normal(0.0, 1.0), &device);
        let [b, ci, h, wi] = shape.x;
        let label = format!(
            "{}/{b}x{ci}x{h}x{wi}->{}{}",
            shape.name,
            shape.c_out,
            if shape.input_grad { "" } else { "-no-dx" }
        );
        for (name, op) in OPS.into_iter().chain([("loss-only", loss_only as Op)]) {
            group.bench_function(BenchmarkId::new(name, &label), |bench| {
                bench.iter(|| {
                    // `loss-only` has no weight: its input must be tracked for a backward.
                    let x = if shape.input_grad || name == "loss-only" {
                        x.clone().require_grad()
                    } else {
                        x.clone()
                    };
                    let out = op(&conv, x.clone());
                    let grads = (out * w.clone()).sum().backward();
                    // Flex is eager: the gradients are computed by now.
                    black_box((x.grad(&grads), conv.weight.val().grad(&grads)))
                })
            });
        }
    }
    group.finish();
}

/// Forward-only dense convolutions (plain Flex inference, no autodiff; the fused node's
/// forward runs the same kernel): input, output channels, kernel, stride. The 256-channel
/// one is left to Flex by the fused path (its tiles would be tiny): both sides are Flex's.
const FORWARD_SHAPES: [(&str, [usize; 4], usize, usize, usize); 5] = [
    ("stem3x3s1", [4, 12, 96, 192], 16, 3, 1),
    ("dense3x3s1", [4, 64, 96, 192], 64, 3, 1),
    ("dense3x3s2", [4, 64, 96, 192], 64, 3, 2),
    ("dense3x3s1", [4, 256, 12, 24], 256, 3, 1),
    ("dense5x5s1", [4, 16, 48, 96], 32, 5, 1),
];

fn conv_forward(c: &mut Criterion) {
    let device = Device::flex();
    set_conv_path(ConvPath::Fused);
    let mut group = c.benchmark_group("conv_forward");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    for (name, x_shape, c_out, kernel, stride) in FORWARD_SHAPES {
        let p = (kernel - 1) / 2;
        let conv = Conv2dConfig::new([x_shape[1], c_out], [kernel; 2])
            .with_stride([stride; 2])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_bias(true)
            .init(&device);
        let x = Tensor::<4>::random(x_shape, Distribution::Normal(0.0, 1.0), &device);
        let [b, ci, h, wi] = x_shape;
        let label = format!("{name}/{b}x{ci}x{h}x{wi}->{c_out}");
        // `conv2d` (the fused path): its dense forward where it applies, else Flex's.
        let ops: [(&str, Op); 2] = [("composed", conv2d_composed), ("fused", conv2d)];
        for (op_name, op) in ops {
            group.bench_function(BenchmarkId::new(op_name, &label), |bench| {
                bench.iter(|| black_box(op(&conv, x.clone())))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, conv_forward, conv_train);
criterion_main!(benches);
