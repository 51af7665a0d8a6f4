//! 2-D convolution with a hand-written backward on Flex.
//!
//! Under autodiff, Flex runs Burn's generic convolution backward: the weight gradient is a
//! convolution of the batch-swapped input with the output gradient as its "kernel" (one per
//! group, with a slice and a slice-assign each, for grouped convolutions), and the input
//! gradient a transposed convolution (one tiny GEMM per batch and group for a depthwise one).
//! Both are slow for the depthwise and 1x1 convolutions of YOLOX-Nano. [`conv2d`] registers
//! ONE graph node instead, whose forward is Flex's own `conv2d` (so its values are those of
//! the composed path, bit for bit), except for dense (`groups == 1`) convolutions: a tiled
//! im2col + GEMM on the `gemm` crate that Flex's matmul runs (this crate's `gemm` module;
//! Flex's forward transposes the whole input to NHWC on one thread and is several times
//! slower), equal to Flex's up to the summation order (~1e-6 relative), and for the 1x1,
//! stride-1, unpadded ones the product `W × x` per image and block of output channels, one
//! rayon task each (Flex runs the same product on one thread). Its backward computes
//!
//! - **depthwise** (`groups == C_in == C_out`): the weight and input gradients directly, one
//!   `(batch, channel)` plane per rayon task; an input row is split into its `stride` phases
//!   (`x[s·j + r]`) once, so every tap is a contiguous multiply-add over an output row that
//!   vectorizes, for any stride, padding, dilation and kernel size;
//! - **dense** (`groups == 1`): the weight gradient as `g[C_out, n] × colsᵀ[n, C_in·k_h·k_w]`
//!   accumulated in place over tiles of output rows, one rayon task per block of columns and
//!   group of images, `cols` the im2col of the tile (a view of the input for a 1x1, stride-1,
//!   unpadded convolution); the input gradient of such a 1x1 convolution is the forward 1x1
//!   product above, of `g` with `Wᵀ` (about twice as fast as a transposed convolution), of the
//!   others `Wᵀ[K, C_out] × g[C_out, n]` per tile added back onto the input (col2im, the
//!   adjoint of the im2col), one image per rayon task (Flex's transposed convolution runs its
//!   scatter on one thread);
//! - other group counts: Burn's backward;
//! - the bias gradient (if any): a per-channel sum.
//!
//! Partial sums are added in a fixed order, so the gradients do not depend on the thread
//! schedule or count.
//!
//! The loops are compiled for AVX-512F, AVX2 and the baseline, and the best one the CPU has
//! runs. The fused node is used where the input, weight and bias are `f32` Flex tensors and
//! at least one is on an autodiff device; in plain Flex `f32` inference the dense forward
//! above runs (no node); everywhere else (other backends and dtypes, other inference)
//! [`conv2d`] runs [`Conv2d::forward`] unchanged.
//!
//! The path can be forced for benchmarking with [`set_conv_path`] or the environment variable
//! `STALEFUSION_CONV` (`fused` or `composed`), read once.

use crate::flex::{as_autodiff, as_flex, autodiff_context};
use crate::gemm::{Strided, gemm};
use crate::switch::PathSwitch;
use crate::zeros::written_zeros;

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::ops::ModuleOps;
use burn::backend::{
    Autodiff, DispatchAutodiffContext, DispatchKindConversion, DispatchTensor, Flex,
    GradientCheckpointingStrategy, TensorMetadata,
};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::DType;
use burn::tensor::ops::ConvOptions;
use rayon::prelude::*;

/// Which implementation [`conv2d`] (and so every YOLOX `BaseConv`) uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvPath {
    /// The fused Flex node where it applies, [`Conv2d::forward`] elsewhere (the default).
    Fused,
    /// Always [`Conv2d::forward`]: the reference, and the "before" of benchmarks.
    Composed,
}

static PATH: PathSwitch = PathSwitch::new("STALEFUSION_CONV", &["fused", "composed"]);

/// The path in use: the last [`set_conv_path`], else `STALEFUSION_CONV` (`fused` or
/// `composed`; read on first use), else [`ConvPath::Fused`].
pub fn conv_path() -> ConvPath {
    match PATH.get() {
        1 => ConvPath::Composed,
        _ => ConvPath::Fused,
    }
}

/// Forces the path of every [`conv2d`] in the process (a benchmarking switch).
pub fn set_conv_path(path: ConvPath) {
    PATH.set(match path {
        ConvPath::Fused => 0,
        ConvPath::Composed => 1,
    });
}

/// `conv.forward(x)`, with the same values and gradients, by the fused node where it applies
/// and [`Conv2d::forward`] elsewhere; see the [module docs](self).
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    match conv_path() {
        ConvPath::Fused => try_conv2d_fused(conv, x).unwrap_or_else(|x| conv2d_composed(conv, *x)),
        ConvPath::Composed => conv2d_composed(conv, x),
    }
}

/// The composed reference: Burn's [`Conv2d::forward`].
pub fn conv2d_composed(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    conv.forward(x)
}

/// The fused node.
///
/// # Panics
/// If it does not apply (see [`try_conv2d_fused`]).
pub fn conv2d_fused(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    try_conv2d_fused(conv, x).unwrap_or_else(|_| {
        panic!(
            "conv2d_fused: needs f32 tensors on Flex, at least one on an autodiff device \
             (or a dense, not pointwise, convolution)"
        )
    })
}

/// The fused node (or, without autodiff, the dense forward alone), or the input back (boxed:
/// it is large) when it does not apply: a tensor not on Flex or not `f32`, an empty input,
/// shapes that do not fit the module (left to [`Conv2d::forward`] to report), autodiff
/// contexts that disagree, or no autodiff and not a dense forward.
pub fn try_conv2d_fused(conv: &Conv2d, x: Tensor<4>) -> Result<Tensor<4>, Box<Tensor<4>>> {
    let weight = conv.weight.val();
    let bias = conv.bias.as_ref().map(|b| b.val());
    let [_, c_in, h, w] = x.dims();
    let [c_out, c_in_per_group, _, _] = weight.dims();
    let groups = conv.groups;
    let supported = x.dims().iter().all(|&n| n > 0)
        && groups > 0
        && c_in_per_group * groups == c_in
        && c_out % groups == 0
        && weight.dims()[2..] == conv.kernel_size
        && x.dtype() == DType::F32
        && weight.dtype() == DType::F32
        && bias
            .as_ref()
            .is_none_or(|b| b.dtype() == DType::F32 && b.dims() == [c_out]);
    if !supported {
        return Err(Box::new(x));
    }
    let padding = [(0, h), (1, w)]
        .map(|(i, size)| padding_pair(&conv.padding, i, size, conv.kernel_size[i], conv.stride[i]));
    let options = ConvOptions::new_with_padding(conv.stride, padding, conv.dilation, groups);
    // An empty output (a kernel wider than the padded input) is left to Burn to handle.
    let has_output = (0..2).all(|i| {
        let (begin, end) = options.padding[i];
        let span = conv.dilation[i] * (conv.kernel_size[i].max(1) - 1) + 1;
        conv.stride[i] > 0 && [h, w][i] + begin + end >= span
    });
    if !has_output {
        return Err(Box::new(x));
    }
    let mut strategy = None;
    let contexts = [autodiff_context(&x), autodiff_context(&weight)];
    for context in contexts
        .into_iter()
        .chain(bias.as_ref().map(autodiff_context))
    {
        if let DispatchAutodiffContext::Enabled(s) = context {
            if strategy.is_some_and(|prev| prev != s) {
                return Err(Box::new(x));
            }
            strategy = Some(s);
        }
    }
    let out = match strategy {
        // Inference: the dense im2col + GEMM where it applies; elsewhere `Conv2d::forward`
        // is already Flex's conv2d.
        None => dense_inference(&x, &weight, bias.as_ref(), &options),
        Some(GradientCheckpointingStrategy::Disabled) => {
            fused_autodiff::<NoCheckpointing>(&x, &weight, bias.as_ref(), options)
        }
        Some(GradientCheckpointingStrategy::Balanced) => {
            fused_autodiff::<BalancedCheckpointing>(&x, &weight, bias.as_ref(), options)
        }
    };
    out.ok_or_else(|| Box::new(x))
}

/// `(begin, end)` padding of axis `i` (0: height, 1: width) of an input of `size` pixels, as
/// `Conv2d::forward` computes it (its helper is private to burn-nn): `Same` pads to
/// `⌈size/stride⌉` outputs, the odd pixel at the end.
fn padding_pair(
    padding: &PaddingConfig2d,
    i: usize,
    size: usize,
    kernel: usize,
    stride: usize,
) -> (usize, usize) {
    match padding {
        PaddingConfig2d::Valid => (0, 0),
        PaddingConfig2d::Explicit(top, left, bottom, right) => {
            [(*top, *bottom), (*left, *right)][i]
        }
        PaddingConfig2d::Same => {
            let out = size.div_ceil(stride);
            let total = (out.saturating_sub(1) * stride + kernel).saturating_sub(size);
            (total / 2, total - total / 2)
        }
    }
}

fn fused_autodiff<C>(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: Option<&Tensor<1>>,
    options: ConvOptions<2>,
) -> Option<Tensor<4>>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (x, x_node) = as_autodiff::<4, C>(x)?.into_parts();
    let (weight, weight_node) = as_autodiff::<4, C>(weight)?.into_parts();
    let out = |bias: Option<FlexTensor>| forward(&x, &weight, bias.as_ref(), &options);
    let saved = || Saved {
        x: x.clone(),
        weight: weight.clone(),
        options: options.clone(),
    };
    let out = match bias {
        None => match ConvBackward
            .prepare::<C>([x_node, weight_node])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(saved(), out(None)),
            OpsKind::UnTracked(prep) => prep.finish(out(None)),
        },
        Some(bias) => {
            let (bias, bias_node) = as_autodiff::<1, C>(bias)?.into_parts();
            match ConvBackward
                .prepare::<C>([x_node, weight_node, bias_node])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(prep) => prep.finish(saved(), out(Some(bias))),
                OpsKind::UnTracked(prep) => prep.finish(out(Some(bias))),
            }
        }
    };
    Some(Tensor::from_primitive::<Autodiff<Flex, C>>(out))
}

/// Fewest output pixels per tile of [`dense_forward`] for it to be used: at 24 (256 channels
/// at 12x24) it was ~10% slower than Flex's forward; at 109 (the fusion's 112 -> 64 channel
/// 3x3 convolution) it is faster, with the AVX-512 GEMM kernels (the neck's inference 0.63x).
const MIN_FORWARD_TILE_PIXELS: usize = 64;

/// The geometry of a dense (`groups == 1`) `f32` convolution, its output size computed as
/// Burn does.
fn dense_geometry(
    x: &FlexTensor,
    weight: &FlexTensor,
    options: &ConvOptions<2>,
) -> Option<Geometry> {
    let x_shape: [usize; 4] = TensorMetadata::shape(x).dims();
    let w_shape: [usize; 4] = TensorMetadata::shape(weight).dims();
    if options.groups != 1 || x.dtype() != DType::F32 || weight.dtype() != DType::F32 {
        return None;
    }
    let out = |i: usize| {
        let (begin, end) = options.padding[i];
        let span = options.dilation[i] * (w_shape[2 + i].max(1) - 1) + 1;
        let padded = (x_shape[2 + i] + begin + end).checked_sub(span)?;
        Some(padded.checked_div(options.stride[i])? + 1)
    };
    let g_shape = [x_shape[0], w_shape[0], out(0)?, out(1)?];
    Some(Geometry::new(x_shape, w_shape, g_shape, options))
}

/// The project's own forward of a dense convolution, where it is faster than Flex's `conv2d`:
/// [`pointwise_forward`] for a 1x1, stride-1, unpadded one, the tiled im2col + GEMM of
/// [`dense_forward`] for the others, unless their tiles would be tiny (many channels, few
/// pixels: no faster than Flex, measured).
fn own_forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    options: &ConvOptions<2>,
) -> Option<FlexTensor> {
    let geo = dense_geometry(x, weight, options)?;
    if geo.is_pointwise() {
        Some(pointwise_forward(x, weight, bias, &geo))
    } else if geo.forward_tile_pixels() >= MIN_FORWARD_TILE_PIXELS {
        Some(dense_forward(x, weight, bias, &geo))
    } else {
        None
    }
}

/// The forward of the fused node: [`own_forward`] where it applies, else Flex's `conv2d`.
fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    options: &ConvOptions<2>,
) -> FlexTensor {
    own_forward(x, weight, bias, options)
        .unwrap_or_else(|| Flex::conv2d(x.clone(), weight.clone(), bias.cloned(), options.clone()))
}

/// Output channels per task of [`pointwise_forward`]: a constant, so that the sums do not
/// depend on the thread count.
const POINTWISE_CHANNELS: usize = 32;

/// A 1x1, stride-1, unpadded convolution as `out_b[rows, n] = W[rows, C_in] × x_b[C_in, n]`
/// per image `b` and block of [`POINTWISE_CHANNELS`] output channels (`n` the image's pixels),
/// one rayon task each, written in place in NCHW, plus the bias. Flex's 1x1 path runs the same
/// product on the calling thread alone.
fn pointwise_forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    geo: &Geometry,
) -> FlexTensor {
    let (c_in, c_out, n) = (geo.c_in, geo.c_out, geo.out_plane());
    let x = x.to_contiguous();
    let x_data = slice(&x);
    let weight = weight.to_contiguous();
    let w_data = slice(&weight);
    let bias = bias.map(|b| b.to_contiguous());
    let bias = bias.as_ref().map(slice);
    let mut out = vec![0.0f32; geo.batch * c_out * n];
    out.par_chunks_mut(c_out * n)
        .enumerate()
        .for_each(|(b, image_out)| {
            let image = &x_data[b * c_in * n..][..c_in * n];
            image_out
                .par_chunks_mut(POINTWISE_CHANNELS * n)
                .enumerate()
                .for_each(|(block, dst)| {
                    let (c0, rows) = (block * POINTWISE_CHANNELS, dst.len() / n);
                    gemm(
                        [rows, n, c_in],
                        dst,
                        Strided::row_major(0, n),
                        false,
                        &w_data[c0 * c_in..][..rows * c_in],
                        Strided::row_major(0, c_in),
                        image,
                        Strided::row_major(0, n),
                    );
                    if let Some(bias) = bias {
                        for (row, bv) in dst.chunks_mut(n).zip(&bias[c0..]) {
                            row.iter_mut().for_each(|d| *d += bv);
                        }
                    }
                });
        });
    FlexTensor::from_data(TensorData::new(
        out,
        [geo.batch, c_out, geo.h.output, geo.w.output],
    ))
}

/// Plain (no autodiff) Flex inference by [`own_forward`], where it applies.
fn dense_inference(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: Option<&Tensor<1>>,
    options: &ConvOptions<2>,
) -> Option<Tensor<4>> {
    let (x, weight) = (as_flex(x)?, as_flex(weight)?);
    let bias = match bias {
        Some(b) => Some(as_flex(b)?),
        None => None,
    };
    let out = own_forward(&x, &weight, bias.as_ref(), options)?;
    Some(Tensor::from_primitive::<Flex>(out))
}

/// The forward of a dense (`groups == 1`) convolution as `W[C_out, K] × cols[K, n]` per tile
/// of output rows of one image (`K = C_in·k_h·k_w`, `cols` the tile's im2col), each tile a
/// rayon task with a scratch im2col reused across the tasks of a thread, plus the bias. Flex's
/// own forward transposes the whole input to NHWC on one thread first, and gathers its im2col
/// pixel by pixel.
fn dense_forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: Option<&FlexTensor>,
    geo: &Geometry,
) -> FlexTensor {
    let (h, w) = (&geo.h, &geo.w);
    let k = geo.c_in * geo.taps();
    let (wo, c_out, plane) = (w.output, geo.c_out, geo.out_plane());
    let rows = (geo.forward_tile_pixels() / wo).clamp(1, h.output);
    let tiles_per_image = h.output.div_ceil(rows);
    let x = x.to_contiguous();
    // A strided convolution's im2col reads each input row's phases, contiguous per tap.
    let phased = w.stride > 1;
    let split = phased.then(|| kernel::split_rows(slice(&x), w));
    let x_data = split.as_deref().unwrap_or(slice(&x));
    let weight = weight.to_contiguous();
    let w_data = slice(&weight);
    let image_len = geo.c_in * geo.in_plane();
    let parts: Vec<Vec<f32>> = (0..geo.batch * tiles_per_image)
        .into_par_iter()
        .map(|i| {
            let (b, oh0) = (i / tiles_per_image, (i % tiles_per_image) * rows);
            let n = rows.min(h.output - oh0) * wo;
            let image = &x_data[b * image_len..][..image_len];
            let mut out = vec![0.0f32; c_out * n];
            with_scratch(k * n, |cols| {
                kernel::im2col(image, geo, oh0, n / wo, phased, 0..k, cols);
                // `out[C_out, n]` and `cols[K, n]` are both row-major `n` wide.
                let (n_wide, k_wide) = (Strided::row_major(0, n), Strided::row_major(0, k));
                gemm(
                    [c_out, n, k],
                    &mut out,
                    n_wide,
                    false,
                    w_data,
                    k_wide,
                    cols,
                    n_wide,
                );
            });
            out
        })
        .collect();
    let bias = bias.map(|b| b.to_contiguous());
    let bias = bias.as_ref().map(slice);
    let mut out = vec![0.0f32; geo.batch * c_out * plane];
    out.par_chunks_exact_mut(plane)
        .enumerate()
        .for_each(|(i, dst_plane)| {
            let (b, co) = (i / c_out, i % c_out);
            let parts = &parts[b * tiles_per_image..][..tiles_per_image];
            for (dst, part) in dst_plane.chunks_mut(rows * wo).zip(parts) {
                let src = &part[co * dst.len()..][..dst.len()];
                match bias {
                    Some(bias) => {
                        let bv = bias[co];
                        dst.iter_mut().zip(src).for_each(|(d, s)| *d = s + bv);
                    }
                    None => dst.copy_from_slice(src),
                }
            }
        });
    FlexTensor::from_data(TensorData::new(out, [geo.batch, c_out, h.output, w.output]))
}

/// The graph node of the fused convolution (two parents without a bias, three with one).
#[derive(Debug)]
struct ConvBackward;

/// What the backward needs: the input and the weight (O(1) clones of their Flex buffers).
#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    weight: FlexTensor,
    options: ConvOptions<2>,
}

impl Backward<Flex, 2> for ConvBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node, weight_node] = ops.parents;
        let grad_out = grads.consume::<Flex>(&ops.node);
        let ids = [x_node, weight_node, None].map(|n| n.map(|n| n.id));
        register_grads(ops.state, grad_out, ids, grads);
    }
}

impl Backward<Flex, 3> for ConvBackward {
    type State = Saved;

    fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [x_node, weight_node, bias_node] = ops.parents;
        let grad_out = grads.consume::<Flex>(&ops.node);
        let ids = [x_node, weight_node, bias_node].map(|n| n.map(|n| n.id));
        register_grads(ops.state, grad_out, ids, grads);
    }
}

/// Computes and registers the gradients of the parents that need one (`[x, weight, bias]`).
fn register_grads(
    s: Saved,
    grad_out: FlexTensor,
    [x_id, weight_id, bias_id]: [Option<NodeId>; 3],
    grads: &mut Gradients,
) {
    let grad_out = grad_out.to_contiguous();
    let x_shape: [usize; 4] = TensorMetadata::shape(&s.x).dims();
    let w_shape: [usize; 4] = TensorMetadata::shape(&s.weight).dims();
    let g_shape: [usize; 4] = TensorMetadata::shape(&grad_out).dims();
    let geo = Geometry::new(x_shape, w_shape, g_shape, &s.options);
    let depthwise = s.options.groups == x_shape[1] && w_shape[0] == x_shape[1] && w_shape[1] == 1;
    let pointwise = s.options.groups == 1 && geo.is_pointwise();
    if let Some(id) = bias_id {
        let gb = kernel::bias_grad(slice(&grad_out), &geo);
        grads.register::<Flex>(id, FlexTensor::from_data(TensorData::new(gb, [geo.c_out])));
    }
    if let Some(id) = x_id {
        let gx = if depthwise {
            let weight = s.weight.to_contiguous();
            let gx = kernel::depthwise_input_grad(slice(&grad_out), slice(&weight), &geo);
            FlexTensor::from_data(TensorData::new(gx, x_shape))
        } else if pointwise {
            // `∂L/∂x = Wᵀ·g` per pixel: the forward 1x1 convolution of `g` with the transposed
            // weight (~2x Flex's transposed convolution on one thread).
            let weight_t = s.weight.transpose(0, 1).to_contiguous();
            let geo_t = Geometry::new(g_shape, [x_shape[1], g_shape[1], 1, 1], x_shape, &s.options);
            pointwise_forward(&grad_out, &weight_t, None, &geo_t)
        } else if s.options.groups == 1 {
            let gx = dense_input_grad(&grad_out, &s.weight, &geo);
            FlexTensor::from_data(TensorData::new(gx, x_shape))
        } else {
            Flex::conv2d_x_backward(
                s.x.clone(),
                s.weight.clone(),
                grad_out.clone(),
                s.options.clone(),
            )
        };
        grads.register::<Flex>(id, gx);
    }
    if let Some(id) = weight_id {
        let gw = if depthwise {
            let x = s.x.to_contiguous();
            let gw = kernel::depthwise_weight_grad(slice(&x), slice(&grad_out), &geo);
            FlexTensor::from_data(TensorData::new(gw, w_shape))
        } else if s.options.groups == 1 {
            let gw = dense_weight_grad(&s.x.to_contiguous(), &grad_out, &geo);
            FlexTensor::from_data(TensorData::new(gw, w_shape))
        } else {
            Flex::conv2d_weight_backward(s.x, s.weight, grad_out, s.options)
        };
        grads.register::<Flex>(id, gw);
    }
}

fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("conv2d: a contiguous f32 tensor")
}

/// One spatial axis of a convolution: `input = stride·output + kernel_index·dilation − pad`.
#[derive(Clone, Copy, Debug)]
struct Axis {
    input: usize,
    output: usize,
    kernel: usize,
    stride: usize,
    dilation: usize,
    pad: usize,
}

/// Where kernel tap `k` of an [`Axis`] reads: for outputs `o ∈ lo..hi` (the valid ones), input
/// `stride·o + offset`, which is element `o − lo + src` of a buffer holding the input's
/// `stride` phases (`x[stride·j + r]`) one after the other.
#[derive(Clone, Copy, Debug)]
struct Tap {
    lo: usize,
    hi: usize,
    src: usize,
    /// The input index read at `o = lo` (meaningless when `lo == hi`).
    first: usize,
}

impl Tap {
    fn len(&self) -> usize {
        self.hi - self.lo
    }
}

impl Axis {
    /// `input − stride·output` for tap `k`: `k·dilation − pad`.
    fn offset(&self, k: usize) -> isize {
        (k * self.dilation) as isize - self.pad as isize
    }

    /// Elements of phase `r`: `⌈(input − r)/stride⌉`.
    fn phase_len(&self, r: usize) -> usize {
        self.input.saturating_sub(r).div_ceil(self.stride)
    }

    fn tap(&self, k: usize) -> Tap {
        let (d, s) = (self.offset(k), self.stride as isize);
        // `stride·o + d = stride·(o + shift) + phase`.
        let (shift, phase) = (d.div_euclid(s), d.rem_euclid(s) as usize);
        let lo = (-shift).max(0);
        let hi = (self.phase_len(phase) as isize - shift)
            .min(self.output as isize)
            .max(lo);
        let phase_start: usize = (0..phase).map(|r| self.phase_len(r)).sum();
        Tap {
            lo: lo as usize,
            hi: hi as usize,
            src: (phase_start as isize + lo + shift).max(0) as usize,
            first: (s * lo + d).max(0) as usize,
        }
    }

    /// The output index that tap `k` maps onto input `i`, if any.
    fn output_of(&self, i: usize, k: usize) -> Option<usize> {
        let t = i as isize - self.offset(k);
        let s = self.stride as isize;
        (t >= 0 && t % s == 0 && ((t / s) as usize) < self.output).then_some((t / s) as usize)
    }
}

/// The shapes of a convolution's backward.
#[derive(Clone, Debug)]
struct Geometry {
    batch: usize,
    c_in: usize,
    c_out: usize,
    h: Axis,
    w: Axis,
    /// The taps of the width axis, by kernel column.
    taps_w: Vec<Tap>,
}

impl Geometry {
    fn new(x: [usize; 4], weight: [usize; 4], grad: [usize; 4], options: &ConvOptions<2>) -> Self {
        let axis = |i: usize| Axis {
            input: x[2 + i],
            output: grad[2 + i],
            kernel: weight[2 + i],
            stride: options.stride[i],
            dilation: options.dilation[i],
            // Only the leading pad moves indices; the trailing one only sizes the output.
            pad: options.padding_begin()[i],
        };
        let (h, w) = (axis(0), axis(1));
        Self {
            batch: x[0],
            c_in: x[1],
            c_out: weight[0],
            taps_w: (0..w.kernel).map(|k| w.tap(k)).collect(),
            h,
            w,
        }
    }

    fn in_plane(&self) -> usize {
        self.h.input * self.w.input
    }

    fn out_plane(&self) -> usize {
        self.h.output * self.w.output
    }

    fn taps(&self) -> usize {
        self.h.kernel * self.w.kernel
    }

    /// Output pixels per tile of the dense forward and input gradient (before rounding to
    /// whole rows): its product `[C_out, K] × [K, n]` under [`TILE_WORK`], its im2col under
    /// [`TILE_FLOATS`].
    fn forward_tile_pixels(&self) -> usize {
        let k = (self.c_in * self.taps()).max(1);
        (TILE_WORK / (self.c_out.max(1) * k)).min(TILE_FLOATS / k)
    }

    /// A 1x1, stride-1, unpadded convolution: a matrix product per pixel.
    fn is_pointwise(&self) -> bool {
        [&self.h, &self.w]
            .iter()
            .all(|a| a.kernel == 1 && a.stride == 1 && a.pad == 0 && a.input == a.output)
    }
}

thread_local! {
    /// Each thread's im2col / col2im buffer, kept between calls: a fresh one per tile or task
    /// (hundreds of KiB) is mapped and unmapped by the allocator every time, and each unmap
    /// interrupts the other cores to flush their TLBs (a sixth of the neck's backward was
    /// spent so).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch buffer, grown to at least `len` floats; its contents are
/// whatever the last user left (`f` must write what it reads). `f` must not reach another
/// [`with_scratch`] on this thread (no rayon inside: a stolen task could).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|scratch| {
        let mut buffer = scratch.borrow_mut();
        if buffer.len() < len {
            buffer.resize(len, 0.0);
        }
        f(&mut buffer[..len])
    })
}

/// Most multiply-adds per tile product of the dense forward and input gradient (192³, once
/// Flex's threshold for a parallel matmul): small enough that one image gives several rayon
/// tasks, for batch-1 inference (tiles sized by memory alone measured no faster at batch 4).
const TILE_WORK: usize = 192 * 192 * 192 - 1;
/// At most this many floats of im2col per tile (1 MiB: cache-sized, bounded memory).
const TILE_FLOATS: usize = 1 << 18;
/// Columns of the weight gradient's `K` per task of [`dense_weight_grad`].
const WEIGHT_GRAD_COLUMNS: usize = 128;
/// Output channels from which [`dense_weight_grad`] lets `gemm` pack `g` rather than the im2col
/// (its AVX-512 microkernel spans 64 rows; fewer channels would leave most of it idle).
const WEIGHT_GRAD_PACK_G: usize = 64;
/// Tasks [`dense_weight_grad`] aims at (the images are split into groups when the columns
/// alone give fewer); a constant, so that the sums do not depend on the thread count.
const WEIGHT_GRAD_TASKS: usize = 8;

/// `∂L/∂W` of a dense (`groups == 1`) convolution, `Σ_tiles g[C_out, n] × colsᵀ[n, K]` over
/// tiles of output rows, `K = C_in·k_h·k_w` and `cols` the tile's im2col (the input itself
/// for a 1x1, stride-1, unpadded convolution).
///
/// One task per block of [`WEIGHT_GRAD_COLUMNS`] of `K` and group of images: it builds only its
/// rows of the im2col and accumulates into its block of the gradient tile after tile, so no
/// partial matrix is made per tile. With [`WEIGHT_GRAD_PACK_G`] output channels or more the
/// block is stored as `∂L/∂Wᵀ`, so that `gemm` packs only `g` (`C_out` rows) and reads the
/// im2col in place; with fewer, as `∂L/∂W`, so that its microkernel's rows run along the
/// block's columns (it then packs the im2col). Image groups are summed in order, so the
/// gradient does not depend on the thread schedule or count.
fn dense_weight_grad(x: &FlexTensor, grad_out: &FlexTensor, geo: &Geometry) -> Vec<f32> {
    let (h, wo) = (&geo.h, geo.w.output);
    let (c_out, k) = (geo.c_out, geo.c_in * geo.taps());
    let (in_plane, plane) = (geo.in_plane(), geo.out_plane());
    let pointwise = geo.is_pointwise();
    let pack_g = c_out >= WEIGHT_GRAD_PACK_G;
    let blocks = k.div_ceil(WEIGHT_GRAD_COLUMNS).max(1);
    let groups = (WEIGHT_GRAD_TASKS / blocks).clamp(1, geo.batch.max(1));
    let per_group = geo.batch.div_ceil(groups);
    let x_data = slice(x);
    let g_data = slice(grad_out);
    let columns_of =
        |block: usize| block * WEIGHT_GRAD_COLUMNS..((block + 1) * WEIGHT_GRAD_COLUMNS).min(k);
    let parts: Vec<Vec<f32>> = (0..groups * blocks)
        .into_par_iter()
        .map(|task| {
            let (group, block) = (task / blocks, task % blocks);
            let columns = columns_of(block);
            let width = columns.len();
            let mut part = vec![0.0f32; width * c_out];
            let dst = if pack_g {
                Strided::col_major(0, c_out)
            } else {
                Strided::row_major(0, width)
            };
            let rows = if pointwise {
                h.output
            } else {
                (TILE_FLOATS / (width * wo)).clamp(1, h.output)
            };
            let mut first = true;
            let images = group * per_group..((group + 1) * per_group).min(geo.batch);
            for b in images {
                let image = &x_data[b * geo.c_in * in_plane..][..geo.c_in * in_plane];
                for oh0 in (0..h.output).step_by(rows) {
                    let n = rows.min(h.output - oh0) * wo;
                    let g = Strided::row_major(b * c_out * plane + oh0 * wo, plane);
                    let mut product = |rhs: &[f32], r: Strided| {
                        gemm([c_out, width, n], &mut part, dst, !first, g_data, g, rhs, r);
                    };
                    if pointwise {
                        // `colsᵀ[n, K]` is the input read with the channels as columns.
                        let at = columns.start * in_plane + oh0 * wo;
                        product(image, Strided::col_major(at, in_plane));
                    } else {
                        with_scratch(width * n, |cols| {
                            kernel::im2col(image, geo, oh0, n / wo, false, columns.clone(), cols);
                            product(cols, Strided::col_major(0, n));
                        });
                    }
                    first = false;
                }
            }
            part
        })
        .collect();
    let mut sum = written_zeros(c_out * k);
    for (task, part) in parts.iter().enumerate() {
        let columns = columns_of(task % blocks);
        let (start, width) = (columns.start, columns.len());
        for co in 0..c_out {
            let dst = &mut sum[co * k + start..][..width];
            if pack_g {
                dst.iter_mut()
                    .zip(part.iter().skip(co).step_by(c_out))
                    .for_each(|(d, v)| *d += v);
            } else {
                let src = &part[co * width..][..width];
                dst.iter_mut().zip(src).for_each(|(d, v)| *d += v);
            }
        }
    }
    sum
}

/// `∂L/∂x` of a dense (`groups == 1`), not pointwise, convolution: per tile of output rows
/// of one image (sized as the forward's), `dcols[K, n] = Wᵀ[K, C_out] × g[C_out, n]` into a
/// scratch matrix, added back onto the input by [`kernel::col2im`], the adjoint of the
/// forward's im2col. Images run in parallel and an image's tiles in order, so the sums do not
/// depend on the thread schedule.
fn dense_input_grad(grad_out: &FlexTensor, weight: &FlexTensor, geo: &Geometry) -> Vec<f32> {
    let (c_out, k) = (geo.c_out, geo.c_in * geo.taps());
    let (wo, plane) = (geo.w.output, geo.out_plane());
    let rows = (geo.forward_tile_pixels() / wo).clamp(1, geo.h.output);
    let weight = weight.to_contiguous();
    let w_data = slice(&weight);
    let g_data = slice(grad_out);
    let image_len = geo.c_in * geo.in_plane();
    let mut dx = written_zeros(geo.batch * image_len);
    dx.par_chunks_exact_mut(image_len)
        .enumerate()
        .for_each(|(b, dx_image)| {
            for oh0 in (0..geo.h.output).step_by(rows) {
                let rows = rows.min(geo.h.output - oh0);
                let n = rows * wo;
                with_scratch(k * n, |dcols| {
                    // `Wᵀ` is the row-major `[C_out, K]` weight read column-major.
                    let g = Strided::row_major(b * c_out * plane + oh0 * wo, plane);
                    let (w_t, d) = (Strided::col_major(0, k), Strided::row_major(0, n));
                    gemm([k, n, c_out], dcols, d, false, w_data, w_t, g_data, g);
                    kernel::col2im(dcols, geo, oh0, rows, dx_image);
                });
            }
        });
    dx
}

/// The loops on plain row-major `f32` slices (`x: [B, C_in, H, W]`, `g: [B, C_out, H_o, W_o]`).
mod kernel {
    use super::*;

    use crate::multiversioned;

    /// `row`'s `stride` phases one after the other (phase `r`: `row[stride·j + r]`).
    #[inline(always)]
    fn split_phases(row: &[f32], axis: &Axis, out: &mut [f32]) {
        let mut at = 0;
        for r in 0..axis.stride {
            for v in row.iter().skip(r).step_by(axis.stride) {
                out[at] = *v;
                at += 1;
            }
        }
    }

    multiversioned! {
        /// One `(batch, channel)` plane of the depthwise weight gradient: `acc[tap][o] +=
        /// g[oh, o]·x[ih, stride·o + offset]`, per tap, over the plane (lanes along the output
        /// row); returns the tap sums.
        fn depthwise_weight_plane(
            x: &[f32],
            g: &[f32],
            geo: &Geometry,
            phases: &mut [f32],
            acc: &mut [f32],
        ) -> Vec<f64> {
            let (h, w) = (&geo.h, &geo.w);
            let (wi, wo) = (w.input, w.output);
            acc.fill(0.0);
            for ih in 0..h.input {
                let row = &x[ih * wi..][..wi];
                let row = if w.stride == 1 {
                    row
                } else {
                    split_phases(row, w, phases);
                    &phases[..wi]
                };
                for kh in 0..h.kernel {
                    let Some(oh) = h.output_of(ih, kh) else { continue };
                    let g_row = &g[oh * wo..][..wo];
                    for (kw, tap) in geo.taps_w.iter().enumerate() {
                        let n = tap.len();
                        let src = &row[tap.src..][..n];
                        let a = &mut acc[(kh * w.kernel + kw) * wo + tap.lo..][..n];
                        for ((a, &gv), &xv) in a.iter_mut().zip(&g_row[tap.lo..tap.hi]).zip(src) {
                            *a += gv * xv;
                        }
                    }
                }
            }
            acc.chunks_exact(wo)
                .map(|a| a.iter().map(|&v| f64::from(v)).sum())
                .collect()
        }
    }

    multiversioned! {
        /// One `(batch, channel)` plane of the depthwise input gradient: each input row
        /// gathers `w[tap]·g[oh, o]` into its phases (contiguous multiply-adds), which are then
        /// interleaved into the row.
        fn depthwise_input_plane(
            g: &[f32],
            weight: &[f32],
            geo: &Geometry,
            phases: &mut [f32],
            dx: &mut [f32],
        ) {
            let (h, w) = (&geo.h, &geo.w);
            let (wi, wo) = (w.input, w.output);
            for (ih, dx_row) in dx.chunks_exact_mut(wi).enumerate() {
                // Stride 1: the row is its only phase; accumulate in place.
                let acc = if w.stride == 1 {
                    &mut dx_row[..]
                } else {
                    phases[..wi].fill(0.0);
                    &mut phases[..wi]
                };
                for kh in 0..h.kernel {
                    let Some(oh) = h.output_of(ih, kh) else { continue };
                    let g_row = &g[oh * wo..][..wo];
                    for (kw, tap) in geo.taps_w.iter().enumerate() {
                        let wv = weight[kh * w.kernel + kw];
                        let n = tap.len();
                        let dst = &mut acc[tap.src..][..n];
                        for (d, &gv) in dst.iter_mut().zip(&g_row[tap.lo..tap.hi]) {
                            *d += wv * gv;
                        }
                    }
                }
                if w.stride > 1 {
                    let mut at = 0;
                    for r in 0..w.stride {
                        for d in dx_row.iter_mut().skip(r).step_by(w.stride) {
                            *d = phases[at];
                            at += 1;
                        }
                    }
                }
            }
        }
    }

    /// `∂L/∂W` of a depthwise convolution, `[C, 1, k_h, k_w]` flattened: per `(batch,
    /// channel)` plane in parallel, summed over the batch in `f64`.
    pub(super) fn depthwise_weight_grad(x: &[f32], g: &[f32], geo: &Geometry) -> Vec<f32> {
        let (c, taps) = (geo.c_in, geo.taps());
        let scratch = || (vec![0.0f32; geo.w.input], vec![0.0f32; taps * geo.w.output]);
        let parts: Vec<Vec<f64>> = x
            .par_chunks_exact(geo.in_plane())
            .zip(g.par_chunks_exact(geo.out_plane()))
            .map_init(scratch, |(phases, acc), (xp, gp)| {
                depthwise_weight_plane(xp, gp, geo, phases, acc)
            })
            .collect();
        let mut sums = vec![0.0f64; c * taps];
        for (i, part) in parts.iter().enumerate() {
            let ch = i % c;
            for (s, v) in sums[ch * taps..][..taps].iter_mut().zip(part) {
                *s += v;
            }
        }
        sums.into_iter().map(|v| v as f32).collect()
    }

    /// `∂L/∂x` of a depthwise convolution, `[B, C, H, W]` flattened, per plane in parallel.
    pub(super) fn depthwise_input_grad(g: &[f32], weight: &[f32], geo: &Geometry) -> Vec<f32> {
        let (c, taps) = (geo.c_in, geo.taps());
        let mut dx = written_zeros(geo.batch * c * geo.in_plane());
        dx.par_chunks_exact_mut(geo.in_plane())
            .zip(g.par_chunks_exact(geo.out_plane()))
            .enumerate()
            .for_each_init(
                || vec![0.0f32; geo.w.input],
                |phases, (i, (dxp, gp))| {
                    let wc = &weight[(i % c) * taps..][..taps];
                    depthwise_input_plane(gp, wc, geo, phases, dxp)
                },
            );
        dx
    }

    /// `∂L/∂bias`: per channel, the sum of the output gradient (`f64` over planes).
    pub(super) fn bias_grad(g: &[f32], geo: &Geometry) -> Vec<f32> {
        let c = geo.c_out;
        let plane = geo.out_plane();
        (0..c)
            .into_par_iter()
            .map(|ch| {
                (0..geo.batch)
                    .map(|b| {
                        let p = &g[(b * c + ch) * plane..][..plane];
                        f64::from(p.iter().sum::<f32>())
                    })
                    .sum::<f64>() as f32
            })
            .collect()
    }

    /// Every row of `x` (rows of `axis.input` floats) split into its `stride` phases.
    pub(super) fn split_rows(x: &[f32], axis: &Axis) -> Vec<f32> {
        let mut out = vec![0.0f32; x.len()];
        out.par_chunks_mut(axis.input * 64)
            .zip(x.par_chunks(axis.input * 64))
            .for_each(|(dst, src)| {
                for (d, s) in dst
                    .chunks_exact_mut(axis.input)
                    .zip(src.chunks_exact(axis.input))
                {
                    split_phases(s, axis, d);
                }
            });
        out
    }

    /// The adjoint of the unphased [`im2col`]: adds `cols` (`[C_in·k_h·k_w, rows·W_o]`, output
    /// rows `oh0..oh0 + rows`) onto the gradient of one image, `dx: [C_in, H, W]`.
    pub(super) fn col2im(cols: &[f32], geo: &Geometry, oh0: usize, rows: usize, dx: &mut [f32]) {
        let (h, w) = (&geo.h, &geo.w);
        let (wi, wo) = (w.input, w.output);
        for (i, src) in cols.chunks_exact(rows * wo).enumerate() {
            let (ci, kh, kw) = (i / geo.taps(), (i / w.kernel) % h.kernel, i % w.kernel);
            let tap = geo.taps_w[kw];
            if tap.lo == tap.hi {
                continue;
            }
            let plane = &mut dx[ci * geo.in_plane()..][..geo.in_plane()];
            for (t, seg) in src.chunks_exact(wo).enumerate() {
                let ih = ((oh0 + t) * h.stride) as isize + h.offset(kh);
                if ih < 0 || ih as usize >= h.input {
                    continue;
                }
                let row = &mut plane[ih as usize * wi..][..wi];
                let seg = &seg[tap.lo..tap.hi];
                if w.stride == 1 {
                    let dst = &mut row[tap.first..][..seg.len()];
                    dst.iter_mut().zip(seg).for_each(|(d, s)| *d += s);
                } else {
                    for (d, s) in row[tap.first..].iter_mut().step_by(w.stride).zip(seg) {
                        *d += s;
                    }
                }
            }
        }
    }

    /// Rows `kk` of the im2col of output rows `oh0..oh0 + rows` of one image `[C_in, H, W]`,
    /// into `cols` as `[kk.len(), rows·W_o]`: of the whole `[C_in·k_h·k_w, rows·W_o]` (row
    /// `(ci·k_h + kh)·k_w + kw`, zero where it reads padding), the rows `kk`; `phased`: each
    /// row of `image` is split into its width-stride phases ([`split_rows`]). Every element
    /// of `cols` is written, so a scratch buffer can be reused.
    pub(super) fn im2col(
        image: &[f32],
        geo: &Geometry,
        oh0: usize,
        rows: usize,
        phased: bool,
        kk: std::ops::Range<usize>,
        cols: &mut [f32],
    ) {
        let (h, w) = (&geo.h, &geo.w);
        let (wi, wo) = (w.input, w.output);
        let n = rows * wo;
        for (i, dst) in kk.zip(cols.chunks_exact_mut(n)) {
            let (ci, kh, kw) = (i / geo.taps(), (i / w.kernel) % h.kernel, i % w.kernel);
            let tap = geo.taps_w[kw];
            let plane = &image[ci * geo.in_plane()..][..geo.in_plane()];
            for (t, seg) in dst.chunks_exact_mut(wo).enumerate() {
                let ih = ((oh0 + t) * h.stride) as isize + h.offset(kh);
                if ih < 0 || ih as usize >= h.input || tap.lo == tap.hi {
                    seg.fill(0.0);
                    continue;
                }
                seg[..tap.lo].fill(0.0);
                seg[tap.hi..].fill(0.0);
                let row = &plane[ih as usize * wi..][..wi];
                let seg = &mut seg[tap.lo..tap.hi];
                if phased {
                    seg.copy_from_slice(&row[tap.src..][..seg.len()]);
                } else if w.stride == 1 {
                    seg.copy_from_slice(&row[tap.first..][..seg.len()]);
                } else {
                    for (d, v) in seg
                        .iter_mut()
                        .zip(row[tap.first..].iter().step_by(w.stride))
                    {
                        *d = *v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isa::{CapGuard, IsaCap, set_isa_cap};
    use burn::module::Param;
    use burn::nn::conv::Conv2dConfig;
    use stalefusion_testkit::uniform;

    /// One test convolution: input shape, output channels, kernel, stride, padding, dilation,
    /// groups, bias.
    #[derive(Clone, Debug)]
    struct Case {
        x: [usize; 4],
        c_out: usize,
        kernel: [usize; 2],
        stride: [usize; 2],
        padding: PaddingConfig2d,
        dilation: [usize; 2],
        groups: usize,
        bias: bool,
    }

    impl Case {
        fn new(x: [usize; 4], c_out: usize, k: usize, stride: usize, groups: usize) -> Self {
            let p = (k - 1) / 2;
            Self {
                x,
                c_out,
                kernel: [k, k],
                stride: [stride, stride],
                padding: PaddingConfig2d::Explicit(p, p, p, p),
                dilation: [1, 1],
                groups,
                bias: false,
            }
        }

        fn depthwise(x: [usize; 4], k: usize, stride: usize) -> Self {
            Self::new(x, x[1], k, stride, x[1])
        }

        fn conv(&self, seed: u64, device: &Device) -> Conv2d {
            let mut conv = Conv2dConfig::new([self.x[1], self.c_out], self.kernel)
                .with_stride(self.stride)
                .with_padding(self.padding.clone())
                .with_dilation(self.dilation)
                .with_groups(self.groups)
                .with_bias(self.bias)
                .init(device);
            let shape = conv.weight.dims();
            conv.weight = Param::from_tensor(uniform(shape, -1.0, 1.0, seed, device));
            if self.bias {
                conv.bias = Some(Param::from_tensor(uniform(
                    [self.c_out],
                    -1.0,
                    1.0,
                    seed + 1,
                    device,
                )));
            }
            conv
        }
    }

    /// The YOLOX shapes (depthwise 3x3 stride 1 and 2, dense 1x1 and 3x3) at odd sizes, and
    /// the other cases the kernels handle: 5x5, dilation, asymmetric `Same` padding, unequal
    /// strides, bias, no padding, several im2col tiles and weight-gradient blocks, and a
    /// grouped convolution (Burn's backward inside the node).
    fn cases() -> Vec<Case> {
        let mut cases = vec![
            Case::depthwise([2, 5, 9, 13], 3, 1),
            Case::depthwise([3, 4, 11, 14], 3, 2),
            Case::depthwise([2, 3, 12, 17], 5, 2),
            Case::new([2, 6, 7, 9], 5, 1, 1, 1),
            Case::new([2, 5, 13, 11], 7, 3, 2, 1),
            Case::new([1, 3, 10, 9], 4, 3, 1, 1),
            Case::new([2, 4, 9, 8], 3, 1, 2, 1),
            // Several tiles: of the im2col (3x3), and of the direct GEMM (1x1).
            Case::new([2, 12, 40, 200], 16, 3, 1, 1),
            Case::new([1, 64, 20, 200], 64, 1, 1, 1),
            Case::new([2, 6, 9, 10], 4, 3, 1, 2),
            // The weight gradient's blocks of `K` (3x3: 180 columns, 2 blocks, 3 image
            // groups; 1x1: 300 columns, 3 blocks, a short last one), with the im2col packed
            // (few output channels) and with `g` packed (64).
            Case::new([3, 20, 9, 11], 6, 3, 1, 1),
            Case::new([2, 300, 5, 6], 4, 1, 1, 1),
            Case::new([2, 20, 6, 7], 64, 3, 1, 1),
        ];
        let mut dilated = Case::depthwise([2, 4, 13, 12], 3, 1);
        dilated.dilation = [2, 3];
        dilated.padding = PaddingConfig2d::Explicit(2, 3, 2, 3);
        let mut same = Case::depthwise([2, 3, 10, 11], 3, 2);
        same.padding = PaddingConfig2d::Same;
        same.stride = [2, 1];
        let mut dense_dilated = Case::new([2, 3, 13, 12], 4, 3, 1, 1);
        dense_dilated.dilation = [2, 3];
        dense_dilated.padding = PaddingConfig2d::Explicit(2, 3, 1, 2);
        let mut dense_strided = Case::new([3, 4, 15, 17], 6, 3, 2, 1);
        dense_strided.stride = [2, 3];
        let mut dense_same = Case::new([2, 3, 10, 11], 5, 4, 2, 1);
        dense_same.padding = PaddingConfig2d::Same;
        let mut valid = Case::new([2, 3, 8, 9], 2, 3, 1, 1);
        valid.padding = PaddingConfig2d::Valid;
        let mut dw_bias = Case::depthwise([2, 4, 7, 9], 3, 2);
        dw_bias.bias = true;
        let mut dense_bias = Case::new([2, 3, 7, 6], 5, 3, 1, 1);
        dense_bias.bias = true;
        let mut pointwise_bias = Case::new([2, 5, 6, 7], 3, 1, 1, 1);
        pointwise_bias.bias = true;
        let mut pointwise_padded = Case::new([2, 5, 6, 7], 3, 1, 1, 1);
        pointwise_padded.padding = PaddingConfig2d::Explicit(1, 0, 1, 2);
        // Dense convolutions with the fusion neck's channel counts (32 or more): `g` packed
        // or not, dilated with uneven padding, an even kernel with `Same` padding, bias.
        let mut wide_dilated = Case::new([2, 32, 13, 12], 4, 3, 1, 1);
        wide_dilated.dilation = [2, 3];
        wide_dilated.padding = PaddingConfig2d::Explicit(2, 3, 1, 2);
        let mut wide_same = Case::new([2, 33, 10, 11], 5, 4, 1, 1);
        wide_same.padding = PaddingConfig2d::Same;
        let mut wide_bias = Case::new([3, 40, 7, 9], 6, 3, 1, 1);
        wide_bias.bias = true;
        cases.extend([
            Case::new([2, 36, 6, 11], 64, 3, 1, 1),
            Case::new([1, 48, 9, 8], 7, 5, 1, 1),
            wide_dilated,
            wide_same,
            wide_bias,
        ]);
        cases.extend([
            dense_dilated,
            dense_strided,
            dilated,
            same,
            dense_same,
            valid,
            dw_bias,
            dense_bias,
            pointwise_bias,
            pointwise_padded,
        ]);
        cases
    }

    use stalefusion_testkit::assert_close_nonzero as assert_close;

    /// Output, and gradients of the input (if it requires one), weight and bias, fused
    /// against composed, for a weighted-sum loss and a plain sum (whose output gradient is a
    /// broadcast, not a contiguous buffer).
    fn check(case: &Case, seed: u64, device: &Device, input_grad: bool) {
        let conv = case.conv(seed, device);
        let x = uniform(case.x, -2.0, 2.0, seed + 2, device);
        let out_shape = conv2d_composed(&conv, x.clone()).dims();
        let w = uniform(out_shape, -1.0, 1.0, seed + 3, device);
        for weighted in [true, false] {
            let run = |fused: bool| {
                let x = if input_grad {
                    x.clone().require_grad()
                } else {
                    x.clone()
                };
                let out = if fused {
                    try_conv2d_fused(&conv, x.clone()).expect("fused applies")
                } else {
                    conv2d_composed(&conv, x.clone())
                };
                let loss = if weighted {
                    (out.clone() * w.clone()).sum()
                } else {
                    out.clone().sum()
                };
                let grads = loss.backward();
                (
                    out.into_data(),
                    x.grad(&grads).map(|g| g.into_data()),
                    conv.weight
                        .val()
                        .grad(&grads)
                        .expect("weight grad")
                        .into_data(),
                    conv.bias
                        .as_ref()
                        .map(|b| b.val().grad(&grads).expect("bias grad").into_data()),
                )
            };
            let (f, c) = (run(true), run(false));
            let what = |s: &str| format!("{s} {case:?} weighted={weighted}");
            // The dense forward is an im2col + GEMM of its own: other summation order.
            assert_close(&what("forward"), f.0, c.0, 1e-5);
            match (f.1, c.1) {
                (Some(a), Some(b)) => assert_close(&what("grad input"), a, b, 1e-4),
                (None, None) => assert!(!input_grad),
                _ => panic!("{}: input gradient on one side only", what("grad input")),
            }
            assert_close(&what("grad weight"), f.2, c.2, 1e-4);
            if let (Some(a), Some(b)) = (f.3, c.3) {
                assert_close(&what("grad bias"), a, b, 1e-4);
            }
        }
    }

    #[test]
    fn gradients_match_composed_under_autodiff() {
        let device = Device::flex().autodiff();
        for (i, case) in cases().iter().enumerate() {
            check(case, 10 * i as u64, &device, true);
        }
    }

    #[test]
    fn gradients_match_composed_with_checkpointing() {
        let device = Device::flex().autodiff().gradient_checkpointing();
        for (i, case) in cases().iter().enumerate().step_by(2) {
            check(case, 1000 + 10 * i as u64, &device, true);
        }
    }

    /// The stem's case: the image needs no gradient, only the weight does.
    #[test]
    fn input_without_gradient() {
        let device = Device::flex().autodiff();
        check(&Case::new([2, 12, 16, 24], 16, 3, 1, 1), 7, &device, false);
        check(&Case::depthwise([2, 4, 9, 10], 3, 2), 8, &device, false);
    }

    /// The AVX-512, AVX2 and baseline builds of the kernels give the composed gradients.
    /// Other tests running meanwhile may pick up the cap: every version is correct, which is
    /// the point.
    #[test]
    fn every_instruction_set_gives_the_same_result() {
        let device = Device::flex().autodiff();
        let _restore = CapGuard::new();
        for cap in [IsaCap::Baseline, IsaCap::Avx2, IsaCap::Best] {
            set_isa_cap(cap);
            check(&Case::depthwise([2, 5, 9, 37], 3, 1), 20, &device, true);
            check(&Case::depthwise([2, 5, 9, 37], 3, 2), 21, &device, true);
        }
    }

    /// The gradients do not depend on the thread schedule (partial sums are added in order).
    #[test]
    fn gradients_are_deterministic() {
        // Bit-exact runs need one instruction set throughout: hold the cap still while the
        // instruction-set test, in this binary, sets it.
        let _cap = CapGuard::new();
        let device = Device::flex().autodiff();
        for case in [
            Case::new([2, 12, 40, 200], 16, 3, 1, 1),
            Case::new([2, 64, 20, 200], 64, 1, 1, 1),
            Case::depthwise([3, 8, 17, 30], 3, 2),
        ] {
            let conv = case.conv(1, &device);
            let x = uniform(case.x, -1.0, 1.0, 2, &device);
            let run = || {
                let x = x.clone().require_grad();
                let out = conv2d_fused(&conv, x.clone());
                let grads = (out.clone() * out).sum().backward();
                (
                    x.grad(&grads).expect("input grad").into_data(),
                    conv.weight
                        .val()
                        .grad(&grads)
                        .expect("weight grad")
                        .into_data(),
                )
            };
            let first = run();
            for _ in 0..3 {
                assert_eq!(run(), first, "{case:?}");
            }
        }
    }

    /// The dense forward (im2col + GEMM), plain and under autodiff, against Burn's
    /// `conv2d`: 3x3 stride 1 and 2, 5x5, padding variants, bias, odd sizes, several tiles.
    #[test]
    fn dense_forward_matches_composed() {
        let mut cases = vec![
            Case::new([2, 5, 13, 11], 7, 3, 1, 1),
            Case::new([3, 4, 11, 14], 6, 3, 2, 1),
            Case::new([2, 3, 17, 12], 4, 5, 1, 1),
            Case::new([1, 3, 12, 17], 5, 5, 2, 1),
            Case::new([2, 12, 40, 200], 16, 3, 1, 1),
            Case::new([1, 64, 9, 30], 64, 3, 2, 1),
            Case::new([2, 5, 6, 7], 3, 1, 2, 1),
            // Many channels, several tiles.
            Case::new([2, 64, 12, 30], 16, 3, 1, 1),
            Case::new([1, 64, 40, 20], 8, 3, 1, 1),
        ];
        for (i, padding) in [
            PaddingConfig2d::Valid,
            PaddingConfig2d::Same,
            PaddingConfig2d::Explicit(0, 2, 1, 0),
        ]
        .into_iter()
        .enumerate()
        {
            let mut case = Case::new([2, 3, 9, 10 + i], 4, 3, 1 + i % 2, 1);
            case.padding = padding;
            cases.push(case);
        }
        let mut dilated = Case::new([2, 3, 13, 12], 4, 3, 1, 1);
        dilated.dilation = [2, 3];
        cases.push(dilated);
        let with_bias: Vec<Case> = cases
            .iter()
            .map(|c| Case {
                bias: true,
                ..c.clone()
            })
            .collect();
        cases.extend(with_bias);
        for (i, case) in cases.iter().enumerate() {
            for (autodiff, device) in [(false, Device::flex()), (true, Device::flex().autodiff())] {
                let conv = case.conv(50 + i as u64, &device);
                let x = uniform(case.x, -2.0, 2.0, 60 + i as u64, &device);
                let fused = try_conv2d_fused(&conv, x.clone()).expect("dense forward applies");
                let composed = conv2d_composed(&conv, x.clone());
                assert_close(
                    &format!("forward {case:?} autodiff={autodiff}"),
                    fused.into_data(),
                    composed.into_data(),
                    1e-5,
                );
                let via_dispatch = conv2d(&conv, x.clone());
                assert_eq!(via_dispatch.dims(), conv2d_composed(&conv, x).dims());
            }
        }
        // Pointwise: blocks of output channels (70 = 32 + 32 + 6), with and without a bias.
        let mut pointwise = [
            Case::new([3, 5, 6, 7], 70, 1, 1, 1),
            Case::new([1, 40, 9, 11], 3, 1, 1, 1),
        ];
        pointwise[1].bias = true;
        let device = Device::flex();
        for (i, case) in pointwise.iter().enumerate() {
            let conv = case.conv(80 + i as u64, &device);
            let x = uniform(case.x, -2.0, 2.0, 90 + i as u64, &device);
            let fused = try_conv2d_fused(&conv, x.clone()).expect("pointwise forward applies");
            let composed = conv2d_composed(&conv, x);
            assert_close(
                &format!("pointwise forward {case:?}"),
                fused.into_data(),
                composed.into_data(),
                1e-5,
            );
        }
        // Many channels on few pixels stay Flex's in inference.
        {
            let case = Case::new([1, 256, 6, 8], 256, 3, 1, 1);
            let conv = case.conv(9, &device);
            let x = uniform(case.x, -1.0, 1.0, 10, &device);
            assert!(try_conv2d_fused(&conv, x.clone()).is_err(), "{case:?}");
            assert_eq!(
                conv2d(&conv, x.clone()).into_data(),
                conv2d_composed(&conv, x).into_data()
            );
        }
    }

    /// Plain inference of a depthwise convolution is not for the node: `conv2d` is
    /// `Conv2d::forward` there.
    #[test]
    fn inference_falls_back_to_composed() {
        let device = Device::flex();
        let case = Case::depthwise([2, 4, 9, 10], 3, 2);
        let conv = case.conv(3, &device);
        let x = uniform(case.x, -1.0, 1.0, 4, &device);
        assert!(try_conv2d_fused(&conv, x.clone()).is_err());
        assert_eq!(
            conv2d(&conv, x.clone()).into_data(),
            conv2d_composed(&conv, x).into_data()
        );
    }

    /// `f64` tensors (here on autodiff Flex) are not for the node; the dispatcher composes.
    #[test]
    fn f64_falls_back_to_composed() {
        let device = Device::flex().autodiff();
        let case = Case::new([2, 3, 6, 7], 4, 3, 1, 1);
        let mut conv = case.conv(5, &device);
        conv.weight = Param::from_tensor(conv.weight.val().cast(DType::F64).detach());
        let x = uniform(case.x, -1.0, 1.0, 6, &device).cast(DType::F64);
        let x = match try_conv2d_fused(&conv, x) {
            Ok(_) => panic!("the fused node ran on f64"),
            Err(x) => *x,
        };
        let out = conv2d(&conv, x.clone());
        assert_eq!(out.dtype(), DType::F64);
        assert_eq!(out.into_data(), conv2d_composed(&conv, x).into_data());
    }

    #[test]
    fn path_switch_selects_the_implementation() {
        // Only checks the switch itself (the node and the composed ops agree anyway).
        set_conv_path(ConvPath::Composed);
        assert_eq!(conv_path(), ConvPath::Composed);
        set_conv_path(ConvPath::Fused);
        assert_eq!(conv_path(), ConvPath::Fused);
    }
}
