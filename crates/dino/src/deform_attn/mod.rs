//! Multi-scale deformable attention (Deformable DETR, Zhu et al. 2021, eq. 3).
//!
//! For every query `q`, head `h`, level `l` and point `p` a bilinear sample of the value map of
//! level `l` at the normalized location `loc[q, h, l, p]` is taken and weighted by
//! `attn[q, h, l, p]`:
//!
//! `out[q, h] = Σ_l Σ_p attn[q, h, l, p] · bilinear(value_l[h], loc[q, h, l, p])`
//!
//! Shapes (batch `B`, value tokens `S = Σ_l H_l·W_l`, heads `M`, channels per head `C_h`,
//! queries `Q`, levels `L`, points `P`):
//! - `value`: `[B, S, M, C_h]`, the levels flattened row-major and concatenated in level order;
//! - `sampling_locations`: `[B, Q, M, L, P, 2]`, `(x, y)` normalized to `0..1` over each level
//!   (`(0, 0)` is the top-left corner of the top-left pixel);
//! - `attention_weights`: `[B, Q, M, L, P]` (already softmaxed over `L·P` by the caller);
//! - output `[B, Q, M·C_h]`.
//!
//! Sampling is bilinear with zero padding and `align_corners = false`, as PyTorch's
//! `grid_sample` and the reference CUDA kernel.
//!
//! Two implementations give the same values and gradients:
//! - [`ms_deform_attn_composed`]: Burn tensor ops (`grid_sample_2d` per level) on any device;
//!   autodiff comes from Burn. It is the reference.
//! - [`ms_deform_attn_fused`]: one hand-written CPU kernel for Flex (plain or under autodiff)
//!   with a hand-written backward for all three inputs.
//!
//! [`ms_deform_attn`] picks the fused op when it can and the composed op otherwise.

mod composed;
mod fused;

pub use composed::ms_deform_attn_composed;
pub use fused::{
    FusedUnsupported, ms_deform_attn_fused, try_ms_deform_attn_fused,
    try_ms_deform_attn_fused_softmax,
};

use burn::tensor::Tensor;
use burn::tensor::activation::softmax;

/// The sizes `(H_l, W_l)` of the value levels and where each level starts in the flattened
/// token axis of the value.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LevelShapes {
    shapes: Vec<[usize; 2]>,
    starts: Vec<usize>,
}

impl LevelShapes {
    /// Levels of the given `[height, width]`, flattened row-major in this order.
    pub fn new(shapes: impl Into<Vec<[usize; 2]>>) -> Self {
        let shapes = shapes.into();
        let mut starts = Vec::with_capacity(shapes.len());
        let mut start = 0;
        for [h, w] in &shapes {
            starts.push(start);
            start += h * w;
        }
        Self { shapes, starts }
    }

    /// The `[height, width]` of each level.
    pub fn shapes(&self) -> &[[usize; 2]] {
        &self.shapes
    }

    /// The index of each level's first token in the flattened value (`level_start_index`).
    pub fn level_start(&self) -> &[usize] {
        &self.starts
    }

    /// The number of levels `L`.
    pub fn num_levels(&self) -> usize {
        self.shapes.len()
    }

    /// The number of value tokens `S = Σ_l H_l·W_l`.
    pub fn num_tokens(&self) -> usize {
        self.shapes.iter().map(|[h, w]| h * w).sum()
    }
}

/// The problem sizes read from the inputs, checked against each other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Dims {
    pub batch: usize,
    pub tokens: usize,
    pub heads: usize,
    pub channels: usize,
    pub queries: usize,
    pub levels: usize,
    pub points: usize,
}

impl Dims {
    pub(crate) fn check(
        value: [usize; 4],
        shapes: &LevelShapes,
        loc: [usize; 6],
        attn: [usize; 5],
    ) -> Self {
        let [batch, tokens, heads, channels] = value;
        let [lb, queries, lh, levels, points, two] = loc;
        assert_eq!(
            tokens,
            shapes.num_tokens(),
            "ms_deform_attn: value has {tokens} tokens, the level shapes {:?} have {}",
            shapes.shapes(),
            shapes.num_tokens()
        );
        assert_eq!(two, 2, "ms_deform_attn: sampling locations end in (x, y)");
        assert_eq!(
            (lb, lh, levels),
            (batch, heads, shapes.num_levels()),
            "ms_deform_attn: sampling locations {loc:?} do not fit value {value:?} over {} levels",
            shapes.num_levels()
        );
        assert_eq!(
            attn,
            [batch, queries, heads, levels, points],
            "ms_deform_attn: attention weights {attn:?} do not fit sampling locations {loc:?}"
        );
        Self {
            batch,
            tokens,
            heads,
            channels,
            queries,
            levels,
            points,
        }
    }
}

/// Multi-scale deformable attention: the fused CPU op where the inputs live on Flex (with or
/// without autodiff, `f32`), the composed reference on any other device.
///
/// See the [module docs](self) for the math and shapes.
pub fn ms_deform_attn(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_weights: Tensor<5>,
) -> Tensor<3> {
    match try_ms_deform_attn_fused(value, shapes, sampling_locations, attention_weights) {
        Ok(out) => out,
        Err(inputs) => {
            let FusedUnsupported {
                value,
                sampling_locations,
                attention_weights,
            } = *inputs;
            ms_deform_attn_composed(value, shapes, sampling_locations, attention_weights)
        }
    }
}

/// Multi-scale deformable attention on attention logits: the weights are the softmax of
/// `attention_logits` (`[B, Q, M, L, P]`) over each query and head's `L·P` samples, as
/// Deformable DETR normalizes them. The fused op computes the softmax inside (forward and
/// backward, in parallel); elsewhere it is Burn's `softmax` before the composed op.
pub fn ms_deform_attn_softmax(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_logits: Tensor<5>,
) -> Tensor<3> {
    match try_ms_deform_attn_fused_softmax(value, shapes, sampling_locations, attention_logits) {
        Ok(out) => out,
        Err(inputs) => {
            let FusedUnsupported {
                value,
                sampling_locations,
                attention_weights: logits,
            } = *inputs;
            let [b, q, m, l, p] = logits.dims();
            let weights = softmax(logits.reshape([b, q, m, l * p]), 3).reshape([b, q, m, l, p]);
            ms_deform_attn_composed(value, shapes, sampling_locations, weights)
        }
    }
}
