//! The fused deformable attention op against the composed reference: forward values and the
//! gradients of value, sampling locations and attention weights (or logits, for the op that
//! applies the softmax inside), within 1e-4.

use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use stalefusion_dino::deform_attn::{
    LevelShapes, ms_deform_attn, ms_deform_attn_composed, ms_deform_attn_fused,
    ms_deform_attn_softmax,
};
use stalefusion_testkit::assert_close_nonzero;

/// A small deterministic generator (SplitMix64) so the test needs no RNG API.
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }

    fn uniform(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| lo + (hi - lo) * self.next_f32()).collect()
    }
}

struct Case {
    shapes: LevelShapes,
    value: TensorData,
    loc: TensorData,
    attn: TensorData,
    /// Weights of the scalar loss `Σ out · w`, so every output element gets its own gradient.
    out_weights: TensorData,
}

/// Random inputs; locations in -0.25..1.25 (some outside the map) with a set of exact
/// boundary values mixed in: 0 and 1 (the map's outer edges), pixel centres and edges, and
/// the last positions where zero padding still sees a pixel (pixel coordinate −1 and W).
fn case(
    seed: u64,
    shapes: LevelShapes,
    batch: usize,
    heads: usize,
    channels: usize,
    queries: usize,
    points: usize,
) -> Case {
    let levels = shapes.num_levels();
    let mut rng = Rng(seed);
    let value = rng.uniform(batch * shapes.num_tokens() * heads * channels, -1.0, 1.0);
    let mut loc = rng.uniform(batch * queries * heads * levels * points * 2, -0.25, 1.25);
    // Exact in f32 for these power-of-two sizes: edges 0 and 1, pixel centre 0.5/size,
    // pixel edge 2/size (pixel coordinate 1.5), pixel coordinate exactly 1 (1.5/size),
    // pixel coordinate −1 (−0.5/size) and W (1 + 0.5/size).
    let special = |size: f32| {
        [
            0.0,
            1.0,
            0.5 / size,
            2.0 / size,
            1.5 / size,
            -0.5 / size,
            1.0 + 0.5 / size,
            0.5,
        ]
    };
    for (i, l) in loc.iter_mut().enumerate() {
        if i % 3 == 0 {
            let k = i / 2;
            let level = (k / points) % levels;
            let [h, w] = shapes.shapes()[level];
            let size = if i % 2 == 0 { w } else { h } as f32;
            let s = special(size);
            *l = s[(i / 3) % s.len()];
        }
    }
    let attn = rng.uniform(batch * queries * heads * levels * points, 0.0, 1.0);
    let out_weights = rng.uniform(batch * queries * heads * channels, -1.0, 1.0);
    let s = shapes.num_tokens();
    Case {
        value: TensorData::new(value, [batch, s, heads, channels]),
        loc: TensorData::new(loc, [batch, queries, heads, levels, points, 2]),
        attn: TensorData::new(attn, [batch, queries, heads, levels, points]),
        out_weights: TensorData::new(out_weights, [batch, queries, heads * channels]),
        shapes,
    }
}

fn assert_close(what: &str, a: &Tensor<3>, b: &Tensor<3>) {
    assert_data_close(what, a.to_data(), b.to_data());
}

/// Fused against composed: `max |a − b| ≤ 1e-4 · max(1, max |b|)`, and not all zero.
fn assert_data_close(what: &str, a: TensorData, b: TensorData) {
    assert_close_nonzero(what, a, b, 1e-4);
}

type Op = fn(Tensor<4>, &LevelShapes, Tensor<6>, Tensor<5>) -> Tensor<3>;

#[test]
fn forward_matches_composed_on_flex() {
    let c = case(1, pow2_levels(), 2, 3, 5, 11, 3);
    let device = Device::flex();
    let run = |op: Op| {
        op(
            Tensor::from_data(c.value.clone(), &device),
            &c.shapes,
            Tensor::from_data(c.loc.clone(), &device),
            Tensor::from_data(c.attn.clone(), &device),
        )
    };
    let composed = run(ms_deform_attn_composed);
    assert_close("forward", &run(ms_deform_attn_fused), &composed);
    assert_close("dispatch", &run(ms_deform_attn), &composed);
}

/// Levels whose sizes are powers of two, so the boundary locations are exact in f32.
fn pow2_levels() -> LevelShapes {
    LevelShapes::new(vec![[4, 8], [2, 4], [1, 2]])
}

/// Values, and gradients of all three inputs, under `Autodiff<Flex>`.
#[test]
fn gradients_match_composed_under_autodiff() {
    check_gradients(
        case(2, pow2_levels(), 2, 2, 4, 9, 4),
        Device::flex().autodiff(),
    );
}

/// Odd level sizes (and a 1-pixel-wide level), four levels, under balanced gradient
/// checkpointing.
#[test]
fn gradients_match_composed_with_odd_levels_and_checkpointing() {
    let levels = LevelShapes::new(vec![[5, 7], [3, 3], [2, 1], [1, 1]]);
    let device = Device::flex().autodiff().gradient_checkpointing();
    check_gradients(case(5, levels, 1, 3, 6, 8, 2), device);
}

/// The head widths the fused kernels compile for a constant channel count (4, 8, 16, 32), and
/// widths around them that run the general loop; the dot products of the backward have a
/// remainder past the last 8 channels at 12 and 33.
#[test]
fn gradients_match_composed_at_every_kernel_width() {
    for (seed, channels) in [(11, 8), (12, 16), (13, 32), (14, 12), (15, 33)] {
        let levels = LevelShapes::new(vec![[6, 10], [3, 5], [2, 3], [1, 2]]);
        check_gradients(
            case(seed, levels, 2, 2, channels, 7, 4),
            Device::flex().autodiff(),
        );
    }
}

/// Enough queries for several blocks per image in both passes (the forward's blocks hold 256
/// queries at 8 heads × 16 points, the backward splits an image of batch 1 into 8), the last
/// block short; each block's value gradient is summed into the same tokens.
#[test]
fn gradients_match_composed_over_several_query_blocks() {
    let levels = LevelShapes::new(vec![[6, 10], [3, 5], [2, 3], [1, 2]]);
    check_gradients(case(16, levels, 1, 8, 8, 600, 4), Device::flex().autodiff());
}

/// The reference for [`ms_deform_attn_softmax`]: Burn's softmax over each query and head's
/// `L·P` logits, then the composed op.
fn composed_softmax(
    value: Tensor<4>,
    shapes: &LevelShapes,
    loc: Tensor<6>,
    logits: Tensor<5>,
) -> Tensor<3> {
    let [b, q, m, l, p] = logits.dims();
    let weights = softmax(logits.reshape([b, q, m, l * p]), 3).reshape([b, q, m, l, p]);
    ms_deform_attn_composed(value, shapes, loc, weights)
}

/// The softmax inside the fused op, on logits spread over −4..4 (some rows nearly one-hot),
/// several query blocks: values on plain Flex, values and gradients (of the logits) under
/// autodiff.
#[test]
fn softmax_inside_the_op_matches_softmax_before_it() {
    let levels = LevelShapes::new(vec![[6, 10], [3, 5], [2, 3], [1, 2]]);
    let mut c = case(21, levels, 2, 8, 8, 300, 4);
    let shape = c.attn.shape().to_vec();
    let weights = c.attn.try_to_vec::<f32>().expect("f32 weights");
    c.attn = TensorData::new(weights.iter().map(|a| 8.0 * a - 4.0).collect(), shape);
    let plain = Device::flex();
    let run = |op: Op| {
        op(
            Tensor::from_data(c.value.clone(), &plain),
            &c.shapes,
            Tensor::from_data(c.loc.clone(), &plain),
            Tensor::from_data(c.attn.clone(), &plain),
        )
    };
    assert_close(
        "forward",
        &run(ms_deform_attn_softmax),
        &run(composed_softmax),
    );
    check_pair(
        c,
        Device::flex().autodiff(),
        ms_deform_attn_softmax,
        composed_softmax,
    );
}

fn check_gradients(c: Case, device: Device) {
    check_pair(c, device, ms_deform_attn_fused, ms_deform_attn_composed);
}

/// `op` against `reference`: the output and the gradients of all three inputs.
fn check_pair(c: Case, device: Device, op: Op, reference: Op) {
    let run = |op: Op| {
        let value = Tensor::<4>::from_data(c.value.clone(), &device).require_grad();
        let loc = Tensor::<6>::from_data(c.loc.clone(), &device).require_grad();
        let attn = Tensor::<5>::from_data(c.attn.clone(), &device).require_grad();
        let out = op(value.clone(), &c.shapes, loc.clone(), attn.clone());
        let w = Tensor::<3>::from_data(c.out_weights.clone(), &device);
        let grads = (out.clone() * w).sum().backward();
        (
            out,
            value.grad(&grads).expect("value grad").to_data(),
            loc.grad(&grads).expect("loc grad").to_data(),
            attn.grad(&grads).expect("attn grad").to_data(),
        )
    };
    let (out_f, gv_f, gl_f, ga_f) = run(op);
    let (out_c, gv_c, gl_c, ga_c) = run(reference);
    assert_close("forward", &out_f, &out_c);
    assert_data_close("grad value", gv_f, gv_c);
    assert_data_close("grad sampling_locations", gl_f, gl_c);
    assert_data_close("grad attention_weights", ga_f, ga_c);
}

/// Only the value is tracked; locations and weights come from the plain Flex device (constants).
#[test]
fn constant_inputs_mix_with_tracked_ones() {
    let c = case(3, pow2_levels(), 1, 2, 3, 6, 2);
    let ad = Device::flex().autodiff();
    let plain = Device::flex();
    let run = |op: Op| {
        let value = Tensor::<4>::from_data(c.value.clone(), &ad).require_grad();
        let out = op(
            value.clone(),
            &c.shapes,
            Tensor::from_data(c.loc.clone(), &plain),
            Tensor::from_data(c.attn.clone(), &plain),
        );
        let w = Tensor::<3>::from_data(c.out_weights.clone(), &ad);
        let grads = (out * w).sum().backward();
        value.grad(&grads).expect("value grad").to_data()
    };
    assert_data_close(
        "grad value",
        run(ms_deform_attn_fused),
        run(ms_deform_attn_composed),
    );
}
