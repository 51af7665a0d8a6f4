//! Multi-scale deformable attention, the composed reference (`grid_sample_2d` + Burn autodiff)
//! against the fused Flex op, on two shapes:
//! - `issue`: 2 images × 8 heads × 32 channels × 2688 queries × 12 points (3 levels × 4
//!   points) over levels 32×64, 16×32, 8×16;
//! - `small`: the `small` preset's encoder layer at batch 4: 8 heads × 8 channels, every one
//!   of the 1530 tokens of the levels 24×48, 12×24, 6×12, 3×6 a query, 16 points (4 levels ×
//!   4 points); the fused op only (the composed one takes seconds here).
//!
//! `cargo bench -p stalefusion-dino --bench deform_attn`

use std::hint::black_box;
use std::time::Duration;

use burn::tensor::{Device, Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use stalefusion_dino::deform_attn::{LevelShapes, ms_deform_attn_composed, ms_deform_attn_fused};

type Op = fn(Tensor<4>, &LevelShapes, Tensor<6>, Tensor<5>) -> Tensor<3>;

/// One benchmark shape.
struct Shape {
    name: &'static str,
    batch: usize,
    heads: usize,
    channels: usize,
    /// Queries; `None`: every value token is a query (the encoder).
    queries: Option<usize>,
    levels: LevelShapes,
    points: usize,
    ops: &'static [(&'static str, Op)],
}

const BOTH: &[(&str, Op)] = &[
    ("composed", ms_deform_attn_composed as Op),
    ("fused", ms_deform_attn_fused as Op),
];
const FUSED: &[(&str, Op)] = &[("fused", ms_deform_attn_fused as Op)];

fn shapes() -> [Shape; 2] {
    [
        Shape {
            name: "issue",
            batch: 2,
            heads: 8,
            channels: 32,
            queries: Some(2688),
            levels: LevelShapes::new(vec![[32, 64], [16, 32], [8, 16]]),
            points: 4,
            ops: BOTH,
        },
        Shape {
            name: "small",
            batch: 4,
            heads: 8,
            channels: 8,
            queries: None,
            levels: LevelShapes::new(vec![[24, 48], [12, 24], [6, 12], [3, 6]]),
            points: 4,
            ops: FUSED,
        },
    ]
}

struct Inputs {
    value: Tensor<4>,
    loc: Tensor<6>,
    attn: Tensor<5>,
}

fn inputs(s: &Shape, device: &Device) -> Inputs {
    let l = s.levels.num_levels();
    let q = s.queries.unwrap_or(s.levels.num_tokens());
    let u = |lo, hi| Distribution::Uniform(lo, hi);
    let (b, m) = (s.batch, s.heads);
    Inputs {
        value: Tensor::random(
            [b, s.levels.num_tokens(), m, s.channels],
            u(-1.0, 1.0),
            device,
        ),
        loc: Tensor::random([b, q, m, l, s.points, 2], u(-0.05, 1.05), device),
        attn: Tensor::random([b, q, m, l, s.points], u(0.0, 1.0 / 6.0), device),
    }
}

fn forward(c: &mut Criterion) {
    let device = Device::flex();
    for s in shapes() {
        let x = inputs(&s, &device);
        let mut group = c.benchmark_group(format!("deform_attn_fwd/{}", s.name));
        group.sample_size(10).warm_up_time(Duration::from_secs(1));
        for &(name, op) in s.ops {
            group.bench_function(name, |bench| {
                bench.iter(|| {
                    let out = op(x.value.clone(), &s.levels, x.loc.clone(), x.attn.clone());
                    black_box(out.into_data())
                })
            });
        }
        group.finish();
    }
}

fn forward_backward(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    for s in shapes() {
        let x = inputs(&s, &device);
        let mut group = c.benchmark_group(format!("deform_attn_fwd_bwd/{}", s.name));
        group
            .sample_size(10)
            .warm_up_time(Duration::from_secs(1))
            .measurement_time(Duration::from_secs(10));
        for &(name, op) in s.ops {
            group.bench_function(name, |bench| {
                bench.iter(|| {
                    let value = x.value.clone().require_grad();
                    let loc = x.loc.clone().require_grad();
                    let attn = x.attn.clone().require_grad();
                    let out = op(value.clone(), &s.levels, loc.clone(), attn.clone());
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
}

criterion_group!(benches, forward, forward_backward);
criterion_main!(benches);
