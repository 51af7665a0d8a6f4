//! The PFN layer's batch norm + ReLU on Flex: Burn's composed ops against the fused op
//! (`stalefusion_kernels::norm_act`), at the `small` preset's shapes (batch 4, 384 x 192
//! image → 48 x 24 = 1152 pillars; LiDAR: 32 points x 11 features → 32 channels, radar:
//! 8 points x 13 features → 16 channels).
//!
//! - `pfn_bn_relu_train/*`: the batch norm + ReLU alone on the linear map's `[B·P·N, C]`
//!   output, forward + backward under `Autodiff<Flex>`, loss `Σ out·w`; `fused-transposed`
//!   feeds the fused op a channel-first `[1, C, B·P·N]` copy instead of the rows layout
//!   (and transposes back), to show what the rows kernels save; `loss-only`: no op, the
//!   loss and its backward alone (included in the others);
//! - `pfn_layer_train/*`: a whole `PfnLayer` forward + backward;
//! - `pfn_layer_infer/*`: a whole `PfnLayer` in inference (running statistics).
//!
//! `cargo bench -p stalefusion-pillars --bench pfn`

use std::hint::black_box;
use std::time::Duration;

use burn::nn::{BatchNorm, BatchNormConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use stalefusion_kernels::norm_act::{
    Activation, NormActPath, batch_norm_act_composed, batch_norm_act_fused, set_norm_act_path,
};
use stalefusion_pillars::PfnLayerConfig;

/// `(name, [B, P, N, D_in], D_out)` of the `small` preset's two encoders.
const LAYERS: [(&str, [usize; 4], usize); 2] = [
    ("lidar", [4, 1152, 32, 11], 32),
    ("radar", [4, 1152, 8, 13], 16),
];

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

/// The PFN layer's batch norm (PointPillars' epsilon and momentum).
fn norm(c: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c)
        .with_epsilon(1e-3)
        .with_momentum(0.01)
        .init(device)
}

fn inputs([b, p, n, d]: [usize; 4], device: &Device) -> (Tensor<4>, Tensor<3>) {
    let points = Tensor::random([b, p, n, d], Distribution::Normal(0.0, 1.0), device);
    // About half the points are real, as in a sparse frame.
    let mask = Tensor::<3>::random([b, p, n], Distribution::Uniform(0.0, 1.0), device)
        .greater_elem(0.5)
        .float();
    (points, mask)
}

type Op = fn(&BatchNorm, Tensor<2>) -> Tensor<2>;

fn composed(norm: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    batch_norm_act_composed(norm, x, Activation::Relu)
}

fn fused(norm: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    batch_norm_act_fused(norm, x, Activation::Relu)
}

fn fused_transposed(norm: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    let [m, c] = x.dims();
    let x = x.swap_dims(0, 1).reshape([1, c, m]);
    batch_norm_act_fused(norm, x, Activation::Relu)
        .reshape([c, m])
        .swap_dims(0, 1)
}

/// No op at all: what the loss and its backward cost in the others.
fn loss_only(_: &BatchNorm, x: Tensor<2>) -> Tensor<2> {
    x
}

fn bn_relu_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "pfn_bn_relu_train");
    let ops: [(&str, Op); 4] = [
        ("composed", composed),
        ("fused", fused),
        ("fused-transposed", fused_transposed),
        ("loss-only", loss_only),
    ];
    for (layer, [b, p, n, _], out) in LAYERS {
        let shape = [b * p * n, out];
        let x = Tensor::<2>::random(shape, Distribution::Normal(0.3, 1.5), &device);
        let w = Tensor::<2>::random(shape, Distribution::Normal(0.0, 1.0), &device);
        for (name, op) in ops {
            let norm = norm(out, &device);
            group.bench_function(BenchmarkId::new(name, layer), |bench| {
                bench.iter(|| {
                    let x = x.clone().require_grad();
                    // The layer's next step: back to `[B, P, N, C]` (a copy if not contiguous).
                    let y = op(&norm, x.clone()).reshape([b, p, n, out]);
                    let grads = (y * w.clone().reshape([b, p, n, out])).sum().backward();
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

fn layer_train(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    let mut group = new_group(c, "pfn_layer_train");
    for (layer, shape, out) in LAYERS {
        let model = PfnLayerConfig::new(shape[3], out).init(&device);
        let (points, mask) = inputs(shape, &device);
        let [b, p, n, _] = shape;
        let w = Tensor::<4>::random([b, p, n, out], Distribution::Normal(0.0, 1.0), &device);
        for (name, path) in PATHS {
            group.bench_function(BenchmarkId::new(name, layer), |bench| {
                set_norm_act_path(path);
                bench.iter(|| {
                    let y = model.forward(points.clone(), mask.clone());
                    black_box((y * w.clone()).sum().backward())
                })
            });
        }
    }
    set_norm_act_path(NormActPath::Fused);
    group.finish();
}

fn layer_infer(c: &mut Criterion) {
    let device = Device::flex();
    let mut group = new_group(c, "pfn_layer_infer");
    for (layer, shape, out) in LAYERS {
        let model = PfnLayerConfig::new(shape[3], out).init(&device);
        let (points, mask) = inputs(shape, &device);
        for (name, path) in PATHS {
            group.bench_function(BenchmarkId::new(name, layer), |bench| {
                set_norm_act_path(path);
                bench.iter(|| black_box(model.forward(points.clone(), mask.clone()).into_data()))
            });
        }
    }
    set_norm_act_path(NormActPath::Fused);
    group.finish();
}

criterion_group!(benches, bn_relu_train, layer_train, layer_infer);
criterion_main!(benches);
