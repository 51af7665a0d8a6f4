//! The fused CPU op for Flex: forward and backward each one pass split by (batch, head) over
//! rayon, registered with burn-autodiff as a single graph node with a hand-written backward.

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
        None => fused_plain(&value, shapes, &sampling_locations, &attention_weights),
        Some(GradientCheckpointingStrategy::Disabled) => fused_autodiff::<NoCheckpointing>(
            &value,
            shapes,
            &sampling_locations,
            &attention_weights,
        ),
        Some(GradientCheckpointingStrategy::Balanced) => fused_autodiff::<BalancedCheckpointing>(
            &value,
            shapes,
            &sampling_locations,
            &attention_weights,
        ),
    };
    out.ok_or_else(|| unsupported(value, sampling_locations, attention_weights))
}

fn fused_plain(
    value: &Tensor<4>,
    shapes: &LevelShapes,
    loc: &Tensor<6>,
    attn: &Tensor<5>,
) -> Option<Tensor<3>> {
    let (value, loc, attn) = (as_flex(value)?, as_flex(loc)?, as_flex(attn)?);
    let out = forward(&value, shapes, &loc, &attn);
    Some(Tensor::from_primitive::<Flex>(out))
}

fn fused_autodiff<C>(
    value: &Tensor<4>,
    shapes: &LevelShapes,
    loc: &Tensor<6>,
    attn: &Tensor<5>,
) -> Option<Tensor<3>>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (value, value_node) = as_autodiff::<4, C>(value)?.into_parts();
    let (loc, loc_node) = as_autodiff::<6, C>(loc)?.into_parts();
    let (attn, attn_node) = as_autodiff::<5, C>(attn)?.into_parts();
    let out = forward(&value, shapes, &loc, &attn);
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

/// What the backward needs: the forward's inputs (O(1) clones of Flex buffers).
#[derive(Clone, Debug)]
struct SavedInputs {
    value: FlexTensor,
    loc: FlexTensor,
    attn: FlexTensor,
    shapes: LevelShapes,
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
            backward(&s.value, &s.shapes, &s.loc, &s.attn, &grad_out);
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

fn forward(
    value: &FlexTensor,
    shapes: &LevelShapes,
    loc: &FlexTensor,
    attn: &FlexTensor,
) -> FlexTensor {
    let d = Dims::check(dims_of(value), shapes, dims_of(loc), dims_of(attn));
    let (value, loc, attn) = (contiguous(value), contiguous(loc), contiguous(attn));
    let out = kernel::forward(&d, shapes, slice(&value), slice(&loc), slice(&attn));
    from_vec(out, [d.batch, d.queries, d.heads * d.channels])
}

fn backward(
    value: &FlexTensor,
    shapes: &LevelShapes,
    loc: &FlexTensor,
    attn: &FlexTensor,
    grad_out: &FlexTensor,
) -> (FlexTensor, FlexTensor, FlexTensor) {
    let value_dims = dims_of::<4>(value);
    let loc_dims = dims_of::<6>(loc);
    let attn_dims = dims_of::<5>(attn);
    let d = Dims::check(value_dims, shapes, loc_dims, attn_dims);
    let (value, loc, attn) = (contiguous(value), contiguous(loc), contiguous(attn));
    let grad_out = contiguous(grad_out);
    let g = kernel::backward(
        &d,
        shapes,
        slice(&value),
        slice(&loc),
        slice(&attn),
        slice(&grad_out),
    );
    (
        from_vec(g.value, value_dims),
        from_vec(g.loc, loc_dims),
        from_vec(g.attn, attn_dims),
    )
}

/// The kernels on plain row-major `f32` slices (the layouts of the [module docs](super)).
pub(crate) mod kernel {
    use super::*;

    /// The pixel coordinate of a normalized location, with the same f32 operations as the
    /// composed path (`grid = 2·loc − 1`, then grid_sample's `(grid + 1)·size/2 − 0.5`), so
    /// both land on the same side of every pixel edge. Its derivative is `size`.
    #[inline]
    fn pixel(loc: f32, size: usize) -> f32 {
        let grid = loc * 2.0 - 1.0;
        (grid + 1.0) * (size as f32 / 2.0) - 0.5
    }

    /// One bilinear sample: the four corners' token indices within the level (`None` outside,
    /// i.e. zero padding), their weights and the weights' derivatives by pixel x and y.
    struct Corners {
        token: [Option<usize>; 4],
        w: [f32; 4],
        dw_dx: [f32; 4],
        dw_dy: [f32; 4],
    }

    #[inline]
    fn corners(loc_x: f32, loc_y: f32, h: usize, w: usize) -> Corners {
        let x = pixel(loc_x, w);
        let y = pixel(loc_y, h);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (gx, gy) = (1.0 - fx, 1.0 - fy);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let at = |xi: i64, yi: i64| {
            (xi >= 0 && yi >= 0 && (xi as usize) < w && (yi as usize) < h)
                .then(|| yi as usize * w + xi as usize)
        };
        Corners {
            token: [
                at(x0, y0),
                at(x0 + 1, y0),
                at(x0, y0 + 1),
                at(x0 + 1, y0 + 1),
            ],
            w: [gx * gy, fx * gy, gx * fy, fx * fy],
            dw_dx: [-gy, gy, -fy, fy],
            dw_dy: [-gx, -fx, gx, fx],
        }
    }

    pub(crate) fn forward(
        d: &Dims,
        shapes: &LevelShapes,
        value: &[f32],
        loc: &[f32],
        attn: &[f32],
    ) -> Vec<f32> {
        let (m, ch, lp) = (d.heads, d.channels, d.levels * d.points);
        // Work by (batch, head): one head's value slice (`S·C_h` floats) stays in cache
        // while all queries sample it. Transpose into `[B, Q, M, C_h]` at the end.
        let per_head: Vec<Vec<f32>> = (0..d.batch * m)
            .into_par_iter()
            .map(|bh| {
                let (b, h) = (bh / m, bh % m);
                let mut out = vec![0.0f32; d.queries * ch];
                for (q, out_q) in out.chunks_exact_mut(ch).enumerate() {
                    let row = (b * d.queries + q) * m + h;
                    for l in 0..d.levels {
                        let [hl, wl] = shapes.shapes()[l];
                        let start = shapes.level_start()[l];
                        for p in 0..d.points {
                            let i = row * lp + l * d.points + p;
                            let a = attn[i];
                            let c = corners(loc[2 * i], loc[2 * i + 1], hl, wl);
                            for k in 0..4 {
                                let Some(t) = c.token[k] else { continue };
                                let coef = a * c.w[k];
                                let base = ((b * d.tokens + start + t) * m + h) * ch;
                                let v = &value[base..base + ch];
                                for (o, &v) in out_q.iter_mut().zip(v) {
                                    *o += coef * v;
                                }
                            }
                        }
                    }
                }
                out
            })
            .collect();
        let mut out = vec![0.0f32; d.batch * d.queries * m * ch];
        for (bh, head) in per_head.iter().enumerate() {
            let (b, h) = (bh / m, bh % m);
            for (q, src) in head.chunks_exact(ch).enumerate() {
                let dst = ((b * d.queries + q) * m + h) * ch;
                out[dst..dst + ch].copy_from_slice(src);
            }
        }
        out
    }

    /// Gradients of the three inputs, in their input layouts.
    pub(crate) struct Grads {
        pub value: Vec<f32>,
        pub loc: Vec<f32>,
        pub attn: Vec<f32>,
    }

    /// One (batch, head)'s gradients: value `[S, C_h]`, locations `[Q, L, P, 2]`, weights
    /// `[Q, L, P]`.
    struct HeadGrads {
        value: Vec<f32>,
        loc: Vec<f32>,
        attn: Vec<f32>,
    }

    pub(crate) fn backward(
        d: &Dims,
        shapes: &LevelShapes,
        value: &[f32],
        loc: &[f32],
        attn: &[f32],
        grad_out: &[f32],
    ) -> Grads {
        let (m, ch, lp, s) = (d.heads, d.channels, d.levels * d.points, d.tokens);
        // The value gradient is a scatter over queries: split the work by (batch, head), whose
        // value slices are disjoint, and transpose back at the end.
        let per_head: Vec<HeadGrads> = (0..d.batch * m)
            .into_par_iter()
            .map(|bh| {
                let (b, h) = (bh / m, bh % m);
                let mut g = HeadGrads {
                    value: vec![0.0; s * ch],
                    loc: vec![0.0; d.queries * lp * 2],
                    attn: vec![0.0; d.queries * lp],
                };
                let mut dots = [0.0f32; 4];
                for q in 0..d.queries {
                    let row = (b * d.queries + q) * m + h;
                    let go = &grad_out[row * ch..(row + 1) * ch];
                    for l in 0..d.levels {
                        let [hl, wl] = shapes.shapes()[l];
                        let start = shapes.level_start()[l];
                        for p in 0..d.points {
                            let i = row * lp + l * d.points + p;
                            let j = q * lp + l * d.points + p;
                            let a = attn[i];
                            let c = corners(loc[2 * i], loc[2 * i + 1], hl, wl);
                            let (mut ga, mut gx, mut gy) = (0.0f32, 0.0f32, 0.0f32);
                            for (k, dot_k) in dots.iter_mut().enumerate() {
                                *dot_k = 0.0;
                                let Some(t) = c.token[k] else { continue };
                                let tok = start + t;
                                let base = ((b * s + tok) * m + h) * ch;
                                let v = &value[base..base + ch];
                                *dot_k = go.iter().zip(v).map(|(g, v)| g * v).sum();
                                let coef = a * c.w[k];
                                let gv = &mut g.value[tok * ch..(tok + 1) * ch];
                                for (gv, &go) in gv.iter_mut().zip(go) {
                                    *gv += coef * go;
                                }
                            }
                            for (k, &dot) in dots.iter().enumerate() {
                                ga += c.w[k] * dot;
                                gx += c.dw_dx[k] * dot;
                                gy += c.dw_dy[k] * dot;
                            }
                            g.attn[j] = ga;
                            // d pixel / d loc = size (see `pixel`).
                            g.loc[2 * j] = a * gx * wl as f32;
                            g.loc[2 * j + 1] = a * gy * hl as f32;
                        }
                    }
                }
                g
            })
            .collect();

        let mut grads = Grads {
            value: vec![0.0; d.batch * s * m * ch],
            loc: vec![0.0; d.batch * d.queries * m * lp * 2],
            attn: vec![0.0; d.batch * d.queries * m * lp],
        };
        for (bh, g) in per_head.iter().enumerate() {
            let (b, h) = (bh / m, bh % m);
            for t in 0..s {
                let dst = ((b * s + t) * m + h) * ch;
                grads.value[dst..dst + ch].copy_from_slice(&g.value[t * ch..(t + 1) * ch]);
            }
            for q in 0..d.queries {
                let row = (b * d.queries + q) * m + h;
                grads.attn[row * lp..(row + 1) * lp].copy_from_slice(&g.attn[q * lp..(q + 1) * lp]);
                grads.loc[row * lp * 2..(row + 1) * lp * 2]
                    .copy_from_slice(&g.loc[q * lp * 2..(q + 1) * lp * 2]);
            }
        }
        grads
    }
}
