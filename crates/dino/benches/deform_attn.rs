//! Multi-scale deformable attention on the shape: 2 images × 8 heads (16 head-batches)
//! × 32 channels × 2688 queries × 12 points (3 levels × 4 points) over levels 32×64, 16×32,
//! 8×16; the composed reference (`grid_sample_2d` + Burn autodiff) against the fused Flex op.
//!
//! `cargo bench -p stalefusion-dino --bench deform_attn`

use std::hint::black_box;
use std::time::Duration;

use burn::tensor::{Device, Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use stalefusion_dino::deform_attn::{LevelShapes, ms_deform_attn_composed, ms_deform_attn_fused};

const B: usize = 2;
const HEADS: usize = 8;
const CH: usize = 32;
const Q: usize = 2688;
const POINTS: usize = 4;

type Op = fn(Tensor<4>, &LevelShapes, Tensor<6>, Tensor<5>) -> Tensor<3>;

struct Inputs {
    value: Tensor<4>,
    loc: Tensor<6>,
    attn: Tensor<5>,
}

fn inputs(shapes: &LevelShapes, device: &Device) -> Inputs {
    let l = shapes.num_levels();
    let u = |lo, hi| Distribution::Uniform(lo, hi);
    Inputs {
        value: Tensor::random([B, shapes.num_tokens(), HEADS, CH], u(-1.0, 1.0), device),
        loc: Tensor::random([B, Q, HEADS, l, POINTS, 2], u(-0.05, 1.05), device),
        attn: Tensor::random([B, Q, HEADS, l, POINTS], u(0.0, 1.0 / 6.0), device),
    }
}

fn forward(c: &mut Criterion) {
    let shapes = LevelShapes::new(vec![[32, 64], [16, 32], [8, 16]]);
    let device = Device::flex();
    let x = inputs(&shapes, &device);
    let mut group = c.benchmark_group("deform_attn_fwd");
    group.sample_size(10).warm_up_time(Duration::from_secs(1));
    for (name, op) in [
        ("composed", ms_deform_attn_composed as Op),
        ("fused", ms_deform_attn_fused as Op),
    ] {
        group.bench_function(name, |bench| {
            bench.iter(|| {
                let out = op(x.value.clone(), &shapes, x.loc.clone(), x.attn.clone());
                black_box(out.into_data())
            })
        });
    }
    group.finish();
}

fn forward_backward(c: &mut Criterion) {
    let shapes = LevelShapes::new(vec![[32, 64], [16, 32], [8, 16]]);
    let device = Device::flex().autodiff();
    let x = inputs(&shapes, &device);
    let mut group = c.benchmark_group("deform_attn_fwd_bwd");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(15));
    for (name, op) in [
        ("composed", ms_deform_attn_composed as Op),
        ("fused", ms_deform_attn_fused as Op),
    ] {
        group.bench_function(name, |bench| {
            bench.iter(|| {
                let value = x.value.clone().require_grad();
                let loc = x.loc.clone().require_grad();
                let attn = x.attn.clone().require_grad();
                let out = op(value.clone(), &shapes, loc.clone(), attn.clone());
                let grads = out.sum().backward();
                black_box((
                    value.grad(&grads).map(|g| g.into_data()),
                    loc.grad(&grads).map(|g| g.into_data()),
                    attn.grad(&grads).map(|g| g.into_data()),
                ))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, forward, forward_backward);
criterion_main!(benches);
