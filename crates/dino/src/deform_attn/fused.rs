//! The fused CPU op for Flex: forward and backward each one parallel pass over blocks of
//! queries, registered with burn-autodiff as a single graph node with a hand-written backward.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{
    Autodiff, DispatchAutodiffContext, DispatchKindConversion, DispatchTensor, Flex,
    GradientCheckpointingStrategy, TensorMetadata,
};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;
use stalefusion_kernels::flex::{as_autodiff, as_flex, autodiff_context};
use stalefusion_kernels::zeros::written_zeros;

use super::{Dims, LevelShapes};

/// The inputs handed back when the fused op cannot run on them (not all on Flex, not `f32`,
/// or autodiff contexts that disagree); [`super::ms_deform_attn`] then runs the composed op.
#[derive(Debug)]
pub struct FusedUnsupported {
    /// `[B, S, M, C_h]`
    pub value: Tensor<4>,
    /// `[B, Q, M, L, P, 2]`
    pub sampling_locations: Tensor<6>,
    /// `[B, Q, M, L, P]`
    pub attention_weights: Tensor<5>,
}

/// The fused deformable attention op.
///
/// # Panics
/// If the inputs are not `f32` tensors on Flex (plain or autodiff); use
/// [`try_ms_deform_attn_fused`] or [`super::ms_deform_attn`] to fall back instead.
pub fn ms_deform_attn_fused(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_weights: Tensor<5>,
) -> Tensor<3> {
    try_ms_deform_attn_fused(value, shapes, sampling_locations, attention_weights).unwrap_or_else(
        |_| panic!("ms_deform_attn_fused: the inputs must be f32 tensors on the Flex backend"),
    )
}

/// The fused deformable attention op, or the inputs back if it cannot run on them.
pub fn try_ms_deform_attn_fused(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_weights: Tensor<5>,
) -> Result<Tensor<3>, Box<FusedUnsupported>> {
    try_fused(
        value,
        shapes,
        sampling_locations,
        attention_weights,
        Weights::Given,
    )
}

/// The fused op on attention logits (the weights are their softmax over each query and
/// head's `L·P` samples, computed inside the op, forward and backward), or the inputs back
/// (with the logits as [`FusedUnsupported::attention_weights`]) if it cannot run on them.
pub fn try_ms_deform_attn_fused_softmax(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_logits: Tensor<5>,
) -> Result<Tensor<3>, Box<FusedUnsupported>> {
    try_fused(
        value,
        shapes,
        sampling_locations,
        attention_logits,
        Weights::Softmax,
    )
}

/// What the op's fourth input is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Weights {
    /// The attention weights themselves.
    Given,
    /// Logits whose softmax over each `(query, head)`'s `L·P` samples are the weights.
    Softmax,
}

fn try_fused(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_weights: Tensor<5>,
    weights: Weights,
) -> Result<Tensor<3>, Box<FusedUnsupported>> {
    let unsupported = |value, sampling_locations, attention_weights| {
        Box::new(FusedUnsupported {
            value,
            sampling_locations,
            attention_weights,
        })
    };
    let f32s = [
        value.dtype(),
        sampling_locations.dtype(),
        attention_weights.dtype(),
    ]
    .iter()
    .all(|&d| d == DType::F32);
    if !f32s {
        return Err(unsupported(value, sampling_locations, attention_weights));
    }
    let contexts = [
        autodiff_context(&value),
        autodiff_context(&sampling_locations),
        autodiff_context(&attention_weights),
    ];
    let mut strategy = None;
    for context in contexts {
        if let DispatchAutodiffContext::Enabled(s) = context {
            if strategy.is_some_and(|prev| prev != s) {
                return Err(unsupported(value, sampling_locations, attention_weights));
            }
            strategy = Some(s);
        }
    }
    let out = match strategy {
        None => fused_plain(
            &value,
            shapes,
            &sampling_locations,
            &attention_weights,
            weights,
        ),
        Some(GradientCheckpointingStrategy::Disabled) => fused_autodiff::<NoCheckpointing>(
            &value,
            shapes,
            &sampling_locations,
            &attention_weights,
            weights,
        ),
        Some(GradientCheckpointingStrategy::Balanced) => fused_autodiff::<BalancedCheckpointing>(
            &value,
            shapes,
            &sampling_locations,
            &attention_weights,
            weights,
        ),
    };
    out.ok_or_else(|| unsupported(value, sampling_locations, attention_weights))
}

fn fused_plain(
    value: &Tensor<4>,
    shapes: &LevelShapes,
    loc: &Tensor<6>,
    attn: &Tensor<5>,
    weights: Weights,
) -> Option<Tensor<3>> {
    let (value, loc, attn) = (as_flex(value)?, as_flex(loc)?, as_flex(attn)?);
    let (out, _) = forward(&value, shapes, &loc, &attn, weights);
    Some(Tensor::from_primitive::<Flex>(out))
}

fn fused_autodiff<C>(
    value: &Tensor<4>,
    shapes: &LevelShapes,
    loc: &Tensor<6>,
    attn: &Tensor<5>,
    weights: Weights,
) -> Option<Tensor<3>>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (value, value_node) = as_autodiff::<4, C>(value)?.into_parts();
    let (loc, loc_node) = as_autodiff::<6, C>(loc)?.into_parts();
    let (attn, attn_node) = as_autodiff::<5, C>(attn)?.into_parts();
    let (out, attn) = forward(&value, shapes, &loc, &attn, weights);
    let out = match MsDeformAttnBackward
        .prepare::<C>([value_node, loc_node, attn_node])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            SavedInputs {
                value,
                loc,
                attn,
                shapes: shapes.clone(),
                weights,
            },
            out,
        ),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex, C>>(out))
}

/// The graph node of the fused op; its backward gives the gradients of all three inputs.
#[derive(Debug)]
struct MsDeformAttnBackward;

/// What the backward needs: the forward's inputs (O(1) clones of Flex buffers), with the
/// attention weights in place of the logits they were computed from.
#[derive(Clone, Debug)]
struct SavedInputs {
    value: FlexTensor,
    loc: FlexTensor,
    attn: FlexTensor,
    shapes: LevelShapes,
    /// What the fourth input was: for logits its gradient goes back through the softmax.
    weights: Weights,
}

impl Backward<Flex, 3> for MsDeformAttnBackward {
    type State = SavedInputs;

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [value_node, loc_node, attn_node] = ops.parents;
        let grad_out = grads.consume::<Flex>(&ops.node);
        let s = ops.state;
        let (grad_value, grad_loc, grad_attn) =
            backward(&s.value, &s.shapes, &s.loc, &s.attn, &grad_out, s.weights);
        if let Some(node) = value_node {
            grads.register::<Flex>(node.id, grad_value);
        }
        if let Some(node) = loc_node {
            grads.register::<Flex>(node.id, grad_loc);
        }
        if let Some(node) = attn_node {
            grads.register::<Flex>(node.id, grad_attn);
        }
    }
}

fn dims_of<const D: usize>(t: &FlexTensor) -> [usize; D] {
    let shape = TensorMetadata::shape(t);
    core::array::from_fn(|i| shape[i])
}

fn contiguous(t: &FlexTensor) -> FlexTensor {
    t.to_contiguous()
}

fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("ms_deform_attn: a contiguous f32 tensor")
}

fn from_vec<const D: usize>(data: Vec<f32>, shape: [usize; D]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape))
}

/// The output, and the attention weights it used (the softmax of the logits, or the given
/// weights).
fn forward(
    value: &FlexTensor,
    shapes: &LevelShapes,
    loc: &FlexTensor,
    attn: &FlexTensor,
    weights: Weights,
) -> (FlexTensor, FlexTensor) {
    let attn_dims = dims_of::<5>(attn);
    let d = Dims::check(dims_of(value), shapes, dims_of(loc), attn_dims);
    let (value, loc, attn) = (contiguous(value), contiguous(loc), contiguous(attn));
    let attn = match weights {
        Weights::Given => attn,
        Weights::Softmax => from_vec(
            kernel::softmax_rows(slice(&attn), d.levels * d.points),
            attn_dims,
        ),
    };
    let out = kernel::forward(&d, shapes, slice(&value), slice(&loc), slice(&attn));
    (
        from_vec(out, [d.batch, d.queries, d.heads * d.channels]),
        attn,
    )
}

fn backward(
    value: &FlexTensor,
    shapes: &LevelShapes,
    loc: &FlexTensor,
    attn: &FlexTensor,
    grad_out: &FlexTensor,
    weights: Weights,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let value_dims = dims_of::<4>(value);
    let loc_dims = dims_of::<6>(loc);
    let attn_dims = dims_of::<5>(attn);
    let d = Dims::check(value_dims, shapes, loc_dims, attn_dims);
    let (value, loc, attn) = (contiguous(value), contiguous(loc), contiguous(attn));
    let grad_out = contiguous(grad_out);
    let mut g = kernel::backward(
        &d,
        shapes,
        slice(&value),
        slice(&loc),
        slice(&attn),
        slice(&grad_out),
    );
    if weights == Weights::Softmax {
        kernel::softmax_rows_backward(&mut g.attn, slice(&attn), d.levels * d.points);
    }
    (
        from_vec(g.value, value_dims),
        from_vec(g.loc, loc_dims),
        from_vec(g.attn, attn_dims),
    )
}

/// The kernels on plain row-major `f32` slices (the layouts of the [module docs](super)).
///
/// Work is split into blocks of one image's queries, all heads. The value is first laid out
/// heads first (`[B, M, S, C_h]`; its own layout interleaves the heads, so a bilinear corner
/// would read `C_h` floats out of every `M·C_h`); the locations, weights and output are read
/// and written in their own layouts, in order. The value gradient, a scatter over queries,
/// has one buffer per block, summed in block order at the end. The per-corner loops are compiled per instruction set
/// ([`multiversioned!`]) and, for the usual head widths, for a constant `C_h`.
pub(crate) mod kernel {
    use super::*;
    use stalefusion_kernels::multiversioned;

    /// The channels per head `C_h`: a compile-time constant for the common widths (the
    /// per-corner loops become a few vector instructions) or a run-time one.
    trait Width: Copy {
        fn get(self) -> usize;
    }

    #[derive(Clone, Copy)]
    struct Fixed<const C: usize>;

    impl<const C: usize> Width for Fixed<C> {
        #[inline(always)]
        fn get(self) -> usize {
            C
        }
    }

    #[derive(Clone, Copy)]
    struct Any(usize);

    impl Width for Any {
        #[inline(always)]
        fn get(self) -> usize {
            self.0
        }
    }

    /// Runs `$body` with `$w` bound to the [`Width`] for `$ch` channels.
    macro_rules! by_width {
        ($ch:expr, $w:ident => $body:expr) => {
            match $ch {
                4 => {
                    let $w = Fixed::<4>;
                    $body
                }
                8 => {
                    let $w = Fixed::<8>;
                    $body
                }
                16 => {
                    let $w = Fixed::<16>;
                    $body
                }
                32 => {
                    let $w = Fixed::<32>;
                    $body
                }
                ch => {
                    let $w = Any(ch);
                    $body
                }
            }
        };
    }

    /// One value level: its size and its first token in the flattened value.
    #[derive(Clone, Copy)]
    struct Level {
        h: usize,
        w: usize,
        start: usize,
    }

    fn levels_of(shapes: &LevelShapes) -> Vec<Level> {
        shapes
            .shapes()
            .iter()
            .zip(shapes.level_start())
            .map(|(&[h, w], &start)| Level { h, w, start })
            .collect()
    }

    /// The pixel coordinate of a normalized location, with the same f32 operations as the
    /// composed path (`grid = 2·loc − 1`, then grid_sample's `(grid + 1)·size/2 − 0.5`), so
    /// both land on the same side of every pixel edge. Its derivative is `size`.
    #[inline(always)]
    fn pixel(loc: f32, size: usize) -> f32 {
        let grid = loc * 2.0 - 1.0;
        (grid + 1.0) * (size as f32 / 2.0) - 0.5
    }

    /// One bilinear sample: the four corners' tokens in the flattened value (`None` outside
    /// the level, i.e. zero padding), their weights and the weights' derivatives by pixel x
    /// and y.
    struct Corners {
        token: [Option<usize>; 4],
        w: [f32; 4],
        dw_dx: [f32; 4],
        dw_dy: [f32; 4],
    }

    #[inline(always)]
    fn corners(loc_x: f32, loc_y: f32, level: &Level) -> Corners {
        let x = pixel(loc_x, level.w);
        let y = pixel(loc_y, level.h);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (gx, gy) = (1.0 - fx, 1.0 - fy);
        // Saturating casts and adds: an infinite location lands outside, not on an overflow.
        let (x0, y0) = (x0 as i64, y0 as i64);
        let (x1, y1) = (x0.saturating_add(1), y0.saturating_add(1));
        let inside = |i: i64, size: usize| i >= 0 && (i as u64) < size as u64;
        let (in_x0, in_x1) = (inside(x0, level.w), inside(x1, level.w));
        let (in_y0, in_y1) = (inside(y0, level.h), inside(y1, level.h));
        let at = |ok: bool, xi: i64, yi: i64| {
            ok.then(|| level.start + yi as usize * level.w + xi as usize)
        };
        Corners {
            token: [
                at(in_x0 && in_y0, x0, y0),
                at(in_x1 && in_y0, x1, y0),
                at(in_x0 && in_y1, x0, y1),
                at(in_x1 && in_y1, x1, y1),
            ],
            w: [gx * gy, fx * gy, gx * fy, fx * fy],
            dw_dx: [-gy, gy, -fy, fy],
            dw_dy: [-gx, -fx, gx, fx],
        }
    }

    /// `y += a·x`, eight lanes at a time through a local array: the form the vectorizer turns
    /// into one vector multiply-add per eight channels (a plain zipped loop of a constant
    /// eight was unrolled into scalar code).
    #[inline(always)]
    fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
        let mut yc = y.chunks_exact_mut(8);
        let mut xc = x.chunks_exact(8);
        for (y, x) in (&mut yc).zip(&mut xc) {
            let mut lanes = [0.0f32; 8];
            for j in 0..8 {
                lanes[j] = y[j] + a * x[j];
            }
            y.copy_from_slice(&lanes);
        }
        for (y, &x) in yc.into_remainder().iter_mut().zip(xc.remainder()) {
            *y += a * x;
        }
    }

    /// `a · b` with eight partial sums added pairwise: a chain `C_h / 8` long instead of
    /// `C_h`, in the same order on every instruction set.
    #[inline(always)]
    fn dot(a: &[f32], b: &[f32]) -> f32 {
        let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
        let tail: f32 = ca
            .remainder()
            .iter()
            .zip(cb.remainder())
            .map(|(x, y)| x * y)
            .sum();
        let mut part = [0.0f32; 8];
        for (x, y) in ca.zip(cb) {
            for j in 0..8 {
                part[j] += x[j] * y[j];
            }
        }
        let p = [
            part[0] + part[4],
            part[1] + part[5],
            part[2] + part[6],
            part[3] + part[7],
        ];
        ((p[0] + p[2]) + (p[1] + p[3])) + tail
    }

    /// What one task, a block of one image's queries, reads.
    struct BlockArgs<'a> {
        levels: &'a [Level],
        points: usize,
        heads: usize,
        /// Value tokens `S`.
        tokens: usize,
        /// The image's values, heads first: `[M, S, C_h]`.
        value: &'a [f32],
        /// The block's sampling locations, `[queries, M, L, P, 2]`.
        loc: &'a [f32],
        /// The block's attention weights, `[queries, M, L, P]`.
        attn: &'a [f32],
    }

    impl<'a> BlockArgs<'a> {
        fn new(
            levels: &'a [Level],
            d: &Dims,
            value: &'a [f32],
            loc: &'a [f32],
            attn: &'a [f32],
        ) -> Self {
            Self {
                levels,
                points: d.points,
                heads: d.heads,
                tokens: d.tokens,
                value,
                loc,
                attn,
            }
        }
    }

    /// The value with the heads first, `[B, M, S, C_h]`: one head's values contiguous.
    fn heads_first(value: &[f32], d: &Dims) -> Vec<f32> {
        let (m, s, ch) = (d.heads, d.tokens, d.channels);
        let mut out = vec![0.0f32; value.len()];
        if out.is_empty() {
            return out;
        }
        out.par_chunks_mut(s * ch)
            .enumerate()
            .for_each(|(bh, dst)| {
                let (b, h) = (bh / m, bh % m);
                for (t, dst) in dst.chunks_exact_mut(ch).enumerate() {
                    let base = ((b * s + t) * m + h) * ch;
                    dst.copy_from_slice(&value[base..base + ch]);
                }
            });
        out
    }

    /// Bilinear samples per forward task (a block of one image's queries, all heads): enough
    /// to pay for a task, few enough for several tasks per image at batch 1.
    const FORWARD_TASK_SAMPLES: usize = 1 << 15;

    /// Backward tasks in all: each has its own value-gradient buffer (`M·S·C_h` floats) summed
    /// afterwards, so a few per core. A function of the shapes only, not of the thread count,
    /// so that the sums are the same on every machine.
    const BACKWARD_TASKS: usize = 8;

    /// Queries per forward block.
    fn forward_queries(d: &Dims) -> usize {
        let per_query = d.heads * d.levels * d.points;
        (FORWARD_TASK_SAMPLES / per_query.max(1)).clamp(1, d.queries.max(1))
    }

    /// Queries per backward block: [`BACKWARD_TASKS`] blocks over the batch, at least 64
    /// queries each.
    fn backward_queries(d: &Dims) -> usize {
        let blocks = (BACKWARD_TASKS / d.batch.max(1)).clamp(1, d.queries.div_ceil(64).max(1));
        d.queries.div_ceil(blocks).max(1)
    }

    multiversioned! {
        /// One block of queries, query by query and head by head (the locations and weights
        /// are read in order; the image's values, `M·S·C_h` floats, stay in cache): its
        /// output rows accumulated into `out` (zeros, `[queries, M, C_h]`).
        fn forward_block<W: Width>(width: W, args: &BlockArgs<'_>, out: &mut [f32]) {
            let ch = width.get();
            let lp = args.levels.len() * args.points;
            let head_len = args.tokens * ch;
            for (row, out_q) in out.chunks_exact_mut(ch).enumerate() {
                let value = &args.value[(row % args.heads) * head_len..][..head_len];
                let loc = &args.loc[row * lp * 2..(row + 1) * lp * 2];
                let attn = &args.attn[row * lp..(row + 1) * lp];
                let mut i = 0;
                for level in args.levels {
                    for _ in 0..args.points {
                        let a = attn[i];
                        let c = corners(loc[2 * i], loc[2 * i + 1], level);
                        for k in 0..4 {
                            let Some(t) = c.token[k] else { continue };
                            axpy(out_q, a * c.w[k], &value[t * ch..(t + 1) * ch]);
                        }
                        i += 1;
                    }
                }
            }
        }
    }

    pub(crate) fn forward(
        d: &Dims,
        shapes: &LevelShapes,
        value: &[f32],
        loc: &[f32],
        attn: &[f32],
    ) -> Vec<f32> {
        let (m, s, ch, lp) = (d.heads, d.tokens, d.channels, d.levels * d.points);
        // Accumulated into: zeros written first (see `written_zeros`).
        let mut out = written_zeros(d.batch * d.queries * m * ch);
        if out.is_empty() || lp == 0 {
            return out;
        }
        let levels = levels_of(shapes);
        let value = heads_first(value, d);
        let block = forward_queries(d);
        let per_image = |n: usize| d.queries * m * n;
        out.par_chunks_mut(per_image(ch))
            .zip(loc.par_chunks(per_image(lp * 2)))
            .zip(attn.par_chunks(per_image(lp)))
            .enumerate()
            .for_each(|(b, ((out, loc), attn))| {
                let value = &value[b * m * s * ch..(b + 1) * m * s * ch];
                out.par_chunks_mut(block * m * ch)
                    .zip(loc.par_chunks(block * m * lp * 2))
                    .zip(attn.par_chunks(block * m * lp))
                    .for_each(|((out, loc), attn)| {
                        let args = BlockArgs::new(&levels, d, value, loc, attn);
                        by_width!(ch, w => forward_block(w, &args, out));
                    });
            });
        out
    }

    /// Rows of softmax per rayon task.
    const SOFTMAX_ROWS: usize = 256;

    /// The softmax of each row of `len` logits: `exp(x − max) / Σ exp(x − max)`, in parallel
    /// over blocks of rows.
    pub(crate) fn softmax_rows(logits: &[f32], len: usize) -> Vec<f32> {
        let mut y = vec![0.0f32; logits.len()];
        if len == 0 {
            return y;
        }
        y.par_chunks_mut(SOFTMAX_ROWS * len)
            .zip(logits.par_chunks(SOFTMAX_ROWS * len))
            .for_each(|(y, x)| {
                for (y, x) in y.chunks_exact_mut(len).zip(x.chunks_exact(len)) {
                    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut sum = 0.0f32;
                    for (y, &x) in y.iter_mut().zip(x) {
                        *y = (x - max).exp();
                        sum += *y;
                    }
                    for y in y.iter_mut() {
                        *y /= sum;
                    }
                }
            });
        y
    }

    /// Turns the gradient of each row of softmax outputs `y` into that of its logits, in
    /// place: `∂L/∂x_i = y_i·(∂L/∂y_i − Σ_j y_j·∂L/∂y_j)`.
    pub(crate) fn softmax_rows_backward(grad: &mut [f32], y: &[f32], len: usize) {
        if len == 0 {
            return;
        }
        grad.par_chunks_mut(SOFTMAX_ROWS * len)
            .zip(y.par_chunks(SOFTMAX_ROWS * len))
            .for_each(|(g, y)| {
                for (g, y) in g.chunks_exact_mut(len).zip(y.chunks_exact(len)) {
                    let dot: f32 = g.iter().zip(y).map(|(g, y)| g * y).sum();
                    for (g, &y) in g.iter_mut().zip(y) {
                        *g = y * (*g - dot);
                    }
                }
            });
    }

    /// Gradients of the three inputs, in their input layouts.
    pub(crate) struct Grads {
        pub value: Vec<f32>,
        pub loc: Vec<f32>,
        pub attn: Vec<f32>,
    }

    /// Where one block writes its gradients: the image's value gradient, heads first
    /// (`[M, S, C_h]`, accumulated, zeros first), the block's location and weight gradients
    /// (the layouts of [`BlockArgs::loc`] and [`BlockArgs::attn`], assigned).
    struct BlockGrads<'a> {
        value: &'a mut [f32],
        loc: &'a mut [f32],
        attn: &'a mut [f32],
    }

    multiversioned! {
        /// One block of queries, in the order of [`forward_block`]: its gradients into `g`.
        fn backward_block<W: Width>(
            width: W,
            args: &BlockArgs<'_>,
            grad_out: &[f32],
            g: &mut BlockGrads<'_>,
        ) {
            let ch = width.get();
            let lp = args.levels.len() * args.points;
            let head_len = args.tokens * ch;
            for (row, go) in grad_out.chunks_exact(ch).enumerate() {
                let head = row % args.heads;
                let value = &args.value[head * head_len..][..head_len];
                let g_value = &mut g.value[head * head_len..][..head_len];
                let loc = &args.loc[row * lp * 2..(row + 1) * lp * 2];
                let attn = &args.attn[row * lp..(row + 1) * lp];
                let g_loc = &mut g.loc[row * lp * 2..(row + 1) * lp * 2];
                let g_attn = &mut g.attn[row * lp..(row + 1) * lp];
                let mut i = 0;
                for level in args.levels {
                    for _ in 0..args.points {
                        let a = attn[i];
                        let c = corners(loc[2 * i], loc[2 * i + 1], level);
                        // dot_k = ∂L/∂out · v_k, zero outside the level.
                        let mut dots = [0.0f32; 4];
                        for (k, dot_k) in dots.iter_mut().enumerate() {
                            let Some(t) = c.token[k] else { continue };
                            *dot_k = dot(go, &value[t * ch..(t + 1) * ch]);
                            axpy(&mut g_value[t * ch..(t + 1) * ch], a * c.w[k], go);
                        }
                        let (mut ga, mut gx, mut gy) = (0.0f32, 0.0f32, 0.0f32);
                        for (k, &dot) in dots.iter().enumerate() {
                            ga += c.w[k] * dot;
                            gx += c.dw_dx[k] * dot;
                            gy += c.dw_dy[k] * dot;
                        }
                        g_attn[i] = ga;
                        // d pixel / d loc = size (see `pixel`).
                        g_loc[2 * i] = a * gx * level.w as f32;
                        g_loc[2 * i + 1] = a * gy * level.h as f32;
                        i += 1;
                    }
                }
            }
        }
    }

    pub(crate) fn backward(
        d: &Dims,
        shapes: &LevelShapes,
        value: &[f32],
        loc: &[f32],
        attn: &[f32],
        grad_out: &[f32],
    ) -> Grads {
        let (m, s, ch, lp) = (d.heads, d.tokens, d.channels, d.levels * d.points);
        let mut grads = Grads {
            // The blocks' sums are added into it; the other two are assigned.
            value: written_zeros(d.batch * s * m * ch),
            loc: vec![0.0; loc.len()],
            attn: vec![0.0; attn.len()],
        };
        if grads.attn.is_empty() || ch == 0 {
            return grads;
        }
        let levels = levels_of(shapes);
        let value = heads_first(value, d);
        let block = backward_queries(d);
        let per_image = |n: usize| d.queries * m * n;
        // Each block's value gradient, heads first (`[M, S, C_h]`), per image.
        let value_grads: Vec<Vec<Vec<f32>>> = grads
            .loc
            .par_chunks_mut(per_image(lp * 2))
            .zip(grads.attn.par_chunks_mut(per_image(lp)))
            .zip(loc.par_chunks(per_image(lp * 2)))
            .zip(attn.par_chunks(per_image(lp)))
            .zip(grad_out.par_chunks(per_image(ch)))
            .enumerate()
            .map(|(b, ((((g_loc, g_attn), loc), attn), grad_out))| {
                let value = &value[b * m * s * ch..(b + 1) * m * s * ch];
                g_loc
                    .par_chunks_mut(block * m * lp * 2)
                    .zip(g_attn.par_chunks_mut(block * m * lp))
                    .zip(loc.par_chunks(block * m * lp * 2))
                    .zip(attn.par_chunks(block * m * lp))
                    .zip(grad_out.par_chunks(block * m * ch))
                    .map(|((((g_loc, g_attn), loc), attn), grad_out)| {
                        let mut g_value = written_zeros(m * s * ch);
                        let args = BlockArgs::new(&levels, d, value, loc, attn);
                        let mut g = BlockGrads {
                            value: &mut g_value,
                            loc: g_loc,
                            attn: g_attn,
                        };
                        by_width!(ch, w => backward_block(w, &args, grad_out, &mut g));
                        g_value
                    })
                    .collect()
            })
            .collect();
        // The blocks' value gradients summed in block order, back in the value's layout.
        grads
            .value
            .par_chunks_mut(m * ch)
            .with_min_len(64)
            .enumerate()
            .for_each(|(r, dst)| {
                let (b, t) = (r / s, r % s);
                for (h, dst) in dst.chunks_exact_mut(ch).enumerate() {
                    let at = (h * s + t) * ch;
                    for block in &value_grads[b] {
                        for (d, &g) in dst.iter_mut().zip(&block[at..at + ch]) {
                            *d += g;
                        }
                    }
                }
            });
        grads
    }
}
