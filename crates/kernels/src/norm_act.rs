//! Batch norm + activation fused into one op on Flex: SiLU after YOLOX's `BaseConv`
//! convolutions, ReLU after the PointPillars PFN's linear map and the dynamic fusion's
//! convolution (and no activation, for free).
//!
//! Composed, the block is a batch norm (in training: mean, centred square, variance,
//! normalize, scale, shift — a handful of full-tensor ops, with copies for the channel-first
//! reductions) and the activation (SiLU: `x · sigmoid(x)`, two more), each a full pass over the
//! activation, mostly single-threaded on Flex. Fused it is:
//!
//! - **training** (autodiff device, [`BatchNorm::training`] enabled): the per-channel batch
//!   mean and biased variance, then one pass writing `act(γ·x̂ + β)`; registered with
//!   burn-autodiff as ONE graph node whose hand-written backward gives the gradients of the
//!   input, `γ` and `β` in two passes. Running statistics are updated exactly as
//!   [`BatchNorm::forward`] does.
//! - **inference** (otherwise): `act((x − μ)·γ/√(σ² + ε) + β)` with the running statistics,
//!   in place over the producer's output (one pass, no allocation).
//!
//! Two memory layouts, both without a copy:
//!
//! - **planes** (`[B, C, S...]` with `Π S > 1`, e.g. a convolution's output): work is split
//!   over channels with rayon (one channel's planes stay in L2 between its passes);
//! - **rows** (`[R, C]`, or any `[B, C, 1...]`: the channel is the contiguous axis, e.g. the
//!   PFN's point-wise batch norm over `[B·P·N, C]`): work is split over chunks of rows, each
//!   giving per-channel partial sums (about the chunk's own mean, for the variance) that are
//!   combined in a fixed order, so results do not depend on the thread count.
//!
//! The sigmoid uses a branch-free `exp` within a few ulp of `f32::exp`, so the loops vectorize;
//! they are compiled for AVX-512F, AVX2 and the baseline, and the best one the CPU has runs.
//! The fused op runs where the input, `γ` and `β` are `f32` Flex tensors (plain or under
//! autodiff); on every other backend or dtype, and for frozen batch norms under autodiff,
//! [`batch_norm_act`] runs the composed Burn ops ([`batch_norm_act_composed`]).
//!
//! The path can be forced for benchmarking with [`set_norm_act_path`] or the environment
//! variable `STALEFUSION_NORM_ACT` (`fused` or `composed`, read once). The wrong-result
//! [`NormActPath::Skip`] is reachable from code only (a benchmark calls the setter), never
//! from the environment of a real run.

use crate::flex::{as_autodiff, as_flex, autodiff_context};
use crate::switch::PathSwitch;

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
use burn::nn::BatchNorm;
use burn::nn::activation::SiLU;
use burn::prelude::*;
use burn::tensor::DType;
use rayon::prelude::*;

/// The activation that follows the batch norm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Activation {
    /// `x · sigmoid(x)`, as [`SiLU`].
    Silu,
    /// `max(x, 0)` with NaN propagated, as Burn's `relu`; its gradient is zero where the
    /// output is `≤ 0` (at 0 included) and passes through elsewhere (NaN included), as Burn's
    /// `relu_backward`.
    Relu,
    /// None: the batch norm alone.
    Identity,
}

impl Activation {
    /// The activation by Burn's own ops (the composed reference).
    pub fn forward<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Activation::Silu => SiLU::new().forward(x),
            Activation::Relu => burn::tensor::activation::relu(x),
            Activation::Identity => x,
        }
    }
}

/// Which implementation [`batch_norm_act`] (and so every YOLOX `BaseConv`, PFN layer and
/// dynamic fusion) uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormActPath {
    /// The fused Flex op where it applies, the composed ops elsewhere (the default).
    Fused,
    /// Always the composed Burn ops: the reference, and the "before" of benchmarks.
    Composed,
    /// No batch norm and no activation at all: the input is returned as is.
    /// For benchmarking only (measuring the rest alone); the results are wrong, so only
    /// [`set_norm_act_path`] selects it, not `STALEFUSION_NORM_ACT`.
    Skip,
}

// `skip` is no name of the variable: index 2 is set by `set_norm_act_path` alone.
static PATH: PathSwitch = PathSwitch::new("STALEFUSION_NORM_ACT", &["fused", "composed"]);

/// The path in use: the last [`set_norm_act_path`], else `STALEFUSION_NORM_ACT` (`fused` or
/// `composed`; read on first use), else [`NormActPath::Fused`].
pub fn norm_act_path() -> NormActPath {
    match PATH.get() {
        1 => NormActPath::Composed,
        2 => NormActPath::Skip,
        _ => NormActPath::Fused,
    }
}

/// Forces the path of every [`batch_norm_act`] (and [`batch_norm_silu`]) in the process (a
/// benchmarking switch).
pub fn set_norm_act_path(path: NormActPath) {
    PATH.set(match path {
        NormActPath::Fused => 0,
        NormActPath::Composed => 1,
        NormActPath::Skip => 2,
    });
}

/// `act(batch_norm(x))` for `x: [B, C, ...]`, exactly as `act.forward(norm.forward(x))`
/// (training behaviour, running-statistic updates and gradients included), by the fused op
/// where it applies and the composed ops elsewhere; see the [module docs](self).
pub fn batch_norm_act<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    act: Activation,
) -> Tensor<D> {
    match norm_act_path() {
        NormActPath::Fused => try_batch_norm_act_fused(norm, x, act)
            .unwrap_or_else(|x| batch_norm_act_composed(norm, *x, act)),
        NormActPath::Composed => batch_norm_act_composed(norm, x, act),
        NormActPath::Skip => x,
    }
}

/// The composed reference: Burn's [`BatchNorm::forward`] then [`Activation::forward`].
pub fn batch_norm_act_composed<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    act: Activation,
) -> Tensor<D> {
    act.forward(norm.forward(x))
}

/// The fused op.
///
/// # Panics
/// If it does not apply (see [`try_batch_norm_act_fused`]).
pub fn batch_norm_act_fused<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    act: Activation,
) -> Tensor<D> {
    try_batch_norm_act_fused(norm, x, act).unwrap_or_else(|_| {
        panic!(
            "batch_norm_act_fused: needs f32 tensors on Flex \
             (and no frozen batch norm under autodiff)"
        )
    })
}

/// The fused op, or the input back (boxed: it is large) when it does not apply: a tensor not
/// on Flex, not `f32`, of rank < 2 or empty; autodiff contexts that disagree; or inference on
/// an autodiff device (a frozen batch norm, whose `γ`/`β` may still need gradients).
pub fn try_batch_norm_act_fused<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    act: Activation,
) -> Result<Tensor<D>, Box<Tensor<D>>> {
    let gamma = norm.gamma.val();
    let beta = norm.beta.val();
    let shape = x.dims();
    let supported = D >= 2
        && shape.iter().all(|&n| n > 0)
        && [x.dtype(), gamma.dtype(), beta.dtype()]
            .iter()
            .all(|&d| d == DType::F32)
        && gamma.dims() == [shape[1]]
        && beta.dims() == [shape[1]];
    if !supported {
        return Err(Box::new(x));
    }
    // The same rule as `BatchNorm::forward`: batch statistics iff the device is autodiff and
    // the layer is not frozen.
    let training = x.device().is_autodiff() && norm.training.is_enabled();
    if training {
        train(norm, x, gamma, beta, act)
    } else {
        inference(norm, x, &gamma, &beta, act)
    }
}

/// `silu(batch_norm(x))`: [`batch_norm_act`] with [`Activation::Silu`].
pub fn batch_norm_silu<const D: usize>(norm: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    batch_norm_act(norm, x, Activation::Silu)
}

/// [`batch_norm_act_composed`] with [`Activation::Silu`]: [`BatchNorm::forward`] then
/// [`SiLU::forward`].
pub fn batch_norm_silu_composed<const D: usize>(norm: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    batch_norm_act_composed(norm, x, Activation::Silu)
}

/// [`batch_norm_act_fused`] with [`Activation::Silu`].
///
/// # Panics
/// If it does not apply (see [`try_batch_norm_act_fused`]).
pub fn batch_norm_silu_fused<const D: usize>(norm: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    batch_norm_act_fused(norm, x, Activation::Silu)
}

/// [`try_batch_norm_act_fused`] with [`Activation::Silu`].
pub fn try_batch_norm_silu_fused<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
) -> Result<Tensor<D>, Box<Tensor<D>>> {
    try_batch_norm_act_fused(norm, x, Activation::Silu)
}

/// The `f32` values of a small tensor (a per-channel vector).
fn values(t: &FlexTensor) -> Option<Vec<f32>> {
    Some(t.to_contiguous().as_slice::<f32>()?.to_vec())
}

fn inference<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    gamma: &Tensor<1>,
    beta: &Tensor<1>,
    act: Activation,
) -> Result<Tensor<D>, Box<Tensor<D>>> {
    if !matches!(autodiff_context(&x), DispatchAutodiffContext::Disabled) {
        return Err(Box::new(x));
    }
    let device = x.device();
    let per_channel = || {
        // As `BatchNorm::forward_inference`: the running statistics move to the input's device.
        let mean = as_flex(&norm.running_mean.value().to_device(&device))?;
        let var = as_flex(&norm.running_var.value().to_device(&device))?;
        let c = TensorMetadata::shape(&mean)[0];
        if mean.dtype() != DType::F32 || var.dtype() != DType::F32 || c != x.dims()[1] {
            return None;
        }
        let gamma = values(&as_flex(gamma)?)?;
        let beta = values(&as_flex(beta)?)?;
        Some(kernel::Affine::from_stats(
            &values(&mean)?,
            &values(&var)?,
            &gamma,
            &beta,
            norm.epsilon,
        ))
    };
    let (Some(affine), Some(flex)) = (per_channel(), as_flex(&x)) else {
        return Err(Box::new(x));
    };
    // Drop the caller's handle so a fresh producer output is uniquely owned: then the op
    // writes in place instead of allocating.
    drop(x);
    let shape = TensorMetadata::shape(&flex);
    let dims = split_dims(shape.dims::<D>());
    let mut flex = owned_contiguous(flex);
    match flex.try_storage_mut::<f32>() {
        Some(data) if data.len() == dims.iter().product::<usize>() => {
            kernel::affine_act_in_place(data, dims, &affine, act)
        }
        _ => {
            let src = flex.to_contiguous();
            let mut data = slice(&src).to_vec();
            kernel::affine_act_in_place(&mut data, dims, &affine, act);
            flex = FlexTensor::from_data(TensorData::new(data, shape));
        }
    }
    Ok(Tensor::from_primitive::<Flex>(flex))
}

/// `t` contiguous, without keeping a second handle on its buffer (so a unique buffer stays
/// unique).
fn owned_contiguous(t: FlexTensor) -> FlexTensor {
    if t.is_contiguous() {
        t
    } else {
        t.to_contiguous()
    }
}

/// `[B, C, rest...]` as `[B, C, Π rest]` (`Π rest = 1` for rank 2).
fn split_dims<const D: usize>(dims: [usize; D]) -> [usize; 3] {
    [dims[0], dims[1], dims[2..].iter().product()]
}

fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("batch_norm_act: a contiguous f32 tensor")
}

fn train<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    act: Activation,
) -> Result<Tensor<D>, Box<Tensor<D>>> {
    let mut strategy = None;
    for context in [
        autodiff_context(&x),
        autodiff_context(&gamma),
        autodiff_context(&beta),
    ] {
        if let DispatchAutodiffContext::Enabled(s) = context {
            if strategy.is_some_and(|prev| prev != s) {
                return Err(Box::new(x));
            }
            strategy = Some(s);
        }
    }
    let fused = match strategy {
        None => None,
        Some(GradientCheckpointingStrategy::Disabled) => {
            train_autodiff::<D, NoCheckpointing>(&x, &gamma, &beta, norm.epsilon, act)
        }
        Some(GradientCheckpointingStrategy::Balanced) => {
            train_autodiff::<D, BalancedCheckpointing>(&x, &gamma, &beta, norm.epsilon, act)
        }
    };
    let Some((out, stats)) = fused else {
        return Err(Box::new(x));
    };
    update_running_stats(norm, &x.device(), stats);
    Ok(out)
}

/// The running-statistic update of `BatchNorm::forward_train`, op for op:
/// `running ← (1 − momentum)·running + momentum·batch`, with the biased batch variance.
fn update_running_stats(norm: &BatchNorm, device: &Device, stats: kernel::BatchStats) {
    let c = stats.mean.len();
    let mean = Tensor::<1>::from_data(TensorData::new(stats.mean, [c]), device);
    let var = Tensor::<1>::from_data(TensorData::new(stats.var, [c]), device);
    let running_mean = norm.running_mean.value_sync().to_device(device);
    let running_var = norm.running_var.value_sync().to_device(device);
    let running_mean = running_mean
        .mul_scalar(1.0 - norm.momentum)
        .add(mean.mul_scalar(norm.momentum));
    let running_var = running_var
        .mul_scalar(1.0 - norm.momentum)
        .add(var.mul_scalar(norm.momentum));
    norm.running_mean.update(running_mean.detach());
    norm.running_var.update(running_var.detach());
}

fn train_autodiff<const D: usize, C>(
    x: &Tensor<D>,
    gamma: &Tensor<1>,
    beta: &Tensor<1>,
    epsilon: f64,
    act: Activation,
) -> Option<(Tensor<D>, kernel::BatchStats)>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (x, x_node) = as_autodiff::<D, C>(x)?.into_parts();
    let (gamma, gamma_node) = as_autodiff::<1, C>(gamma)?.into_parts();
    let (beta, beta_node) = as_autodiff::<1, C>(beta)?.into_parts();
    let params = kernel::NormParams {
        gamma: values(&gamma)?,
        beta: values(&beta)?,
        epsilon,
        act,
    };
    let shape = TensorMetadata::shape(&x);
    let x = x.to_contiguous();
    let (out, stats) = kernel::train_forward(slice(&x), split_dims(shape.dims::<D>()), &params);
    let out = FlexTensor::from_data(TensorData::new(out, shape));
    let out = match BatchNormActBackward
        .prepare::<C>([x_node, gamma_node, beta_node])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            Saved {
                x,
                params,
                stats: stats.clone(),
            },
            out,
        ),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Some((Tensor::from_primitive::<Autodiff<Flex, C>>(out), stats))
}

/// The graph node of the fused training op; its backward gives the gradients of the input,
/// `γ` and `β`.
#[derive(Debug)]
struct BatchNormActBackward;

/// What the backward needs: the input (an O(1) clone of its Flex buffer), the affine
/// parameters, the activation and the batch statistics; everything else (the ReLU mask
/// included: it is the sign of the recomputed pre-activation, bit for bit the forward's) is
/// recomputed.
#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    params: kernel::NormParams,
    stats: kernel::BatchStats,
}

impl Backward<Flex, 3> for BatchNormActBackward {
    type State = Saved;

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [x_node, gamma_node, beta_node] = ops.parents;
        let grad_out = grads.consume::<Flex>(&ops.node).to_contiguous();
        let s = ops.state;
        let shape = TensorMetadata::shape(&s.x);
        let c = s.params.gamma.len();
        let plane = shape.num_elements() / (shape[0] * c);
        let g = kernel::train_backward(
            slice(&s.x),
            slice(&grad_out),
            [shape[0], c, plane],
            &s.params,
            &s.stats,
        );
        if let Some(node) = x_node {
            grads.register::<Flex>(node.id, FlexTensor::from_data(TensorData::new(g.x, shape)));
        }
        if let Some(node) = gamma_node {
            grads.register::<Flex>(
                node.id,
                FlexTensor::from_data(TensorData::new(g.gamma, [c])),
            );
        }
        if let Some(node) = beta_node {
            grads.register::<Flex>(node.id, FlexTensor::from_data(TensorData::new(g.beta, [c])));
        }
    }
}

/// The kernels on plain row-major `f32` slices of `[B, C, P]` (`P`: the product of the
/// spatial dimensions; `P = 1` is the rows layout `[B, C]`).
pub(crate) mod kernel {
    use super::*;

    /// Per-channel batch mean and biased (population) variance, as `batch_norm_train`.
    #[derive(Clone, Debug)]
    pub(crate) struct BatchStats {
        pub mean: Vec<f32>,
        pub var: Vec<f32>,
    }

    /// The batch norm's affine parameters, `ε` and the activation, for the training kernels.
    #[derive(Clone, Debug)]
    pub(crate) struct NormParams {
        pub gamma: Vec<f32>,
        pub beta: Vec<f32>,
        pub epsilon: f64,
        pub act: Activation,
    }

    /// Per-channel `y = (x − mean)·scale + beta`.
    #[derive(Clone, Debug)]
    pub(crate) struct Affine {
        pub mean: Vec<f32>,
        pub scale: Vec<f32>,
        pub beta: Vec<f32>,
    }

    /// `1 / √(σ² + ε)`, with the f32 operations of the composed path (`ε` added in f32).
    #[inline]
    fn inv_std(var: f32, epsilon: f64) -> f32 {
        1.0 / (var + epsilon as f32).sqrt()
    }

    impl Affine {
        pub(crate) fn from_stats(
            mean: &[f32],
            var: &[f32],
            gamma: &[f32],
            beta: &[f32],
            epsilon: f64,
        ) -> Self {
            Self {
                mean: mean.to_vec(),
                // The same expression as `train_channel` and the backward kernels: the ReLU
                // mask recomputed by the backward must be the forward's bit for bit.
                scale: var
                    .iter()
                    .zip(gamma)
                    .map(|(&v, &g)| g * inv_std(v, epsilon))
                    .collect(),
                beta: beta.to_vec(),
            }
        }
    }

    /// `eˣ` within 4e-7 relative (Cephes `expf`'s polynomial), branch-free so that loops over it vectorize; the
    /// argument is clamped to `[-87, 88]` (the normal range), NaN stays NaN.
    #[inline(always)]
    pub(crate) fn exp(x: f32) -> f32 {
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        // Adding 1.5·2²³ rounds to an integer, which then sits in the low mantissa bits.
        const ROUND: f32 = 12_582_912.0;
        let x = x.clamp(-87.0, 88.0);
        let shifted = x * std::f32::consts::LOG2_E + ROUND;
        let n = shifted - ROUND;
        let k = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
        let r = x - n * LN2_HI - n * LN2_LO;
        let mut p = 1.987_569_1e-4;
        p = p * r + 1.398_199_9e-3;
        p = p * r + 8.333_452e-3;
        p = p * r + 4.166_579_6e-2;
        p = p * r + 1.666_666_5e-1;
        p = p * r + 0.5;
        let y = p * r * r + r + 1.0;
        // k ∈ [-126, 127] after the clamp: 2ᵏ is a normal float.
        y * f32::from_bits((k.wrapping_add(127) as u32) << 23)
    }

    #[inline(always)]
    pub(crate) fn sigmoid(z: f32) -> f32 {
        1.0 / (1.0 + exp(-z))
    }

    /// An activation as the kernels see it: monomorphized into each loop, so the loops stay
    /// branch-free and vectorize.
    pub(crate) trait Act {
        /// `act(z)`.
        fn value(z: f32) -> f32;
        /// `g · act'(z)`.
        fn grad(g: f32, z: f32) -> f32;
    }

    pub(crate) struct SiluAct;
    pub(crate) struct ReluAct;
    pub(crate) struct IdentityAct;

    impl Act for SiluAct {
        #[inline(always)]
        fn value(z: f32) -> f32 {
            z * sigmoid(z)
        }
        #[inline(always)]
        fn grad(g: f32, z: f32) -> f32 {
            let s = sigmoid(z);
            g * s * (1.0 + z * (1.0 - s))
        }
    }

    impl Act for ReluAct {
        // `z <= 0` is false for NaN: NaN propagates and keeps its gradient, as Flex's `relu`
        // and `relu_backward` (which masks `output <= 0`, and `relu(z) <= 0` iff `z <= 0`).
        #[inline(always)]
        fn value(z: f32) -> f32 {
            if z <= 0.0 { 0.0 } else { z }
        }
        #[inline(always)]
        fn grad(g: f32, z: f32) -> f32 {
            if z <= 0.0 { 0.0 } else { g }
        }
    }

    impl Act for IdentityAct {
        #[inline(always)]
        fn value(z: f32) -> f32 {
            z
        }
        #[inline(always)]
        fn grad(g: f32, _z: f32) -> f32 {
            g
        }
    }

    /// `$body` with `$a` the kernel type of the activation `$act`.
    macro_rules! with_act {
        ($act:expr, $a:ident => $body:expr) => {
            match $act {
                Activation::Silu => {
                    type $a = SiluAct;
                    $body
                }
                Activation::Relu => {
                    type $a = ReluAct;
                    $body
                }
                Activation::Identity => {
                    type $a = IdentityAct;
                    $body
                }
            }
        };
    }

    const LANES: usize = 8;
    /// Partial sums stay in f32 lanes for this many elements, then go into an f64 total.
    const BLOCK: usize = 1024;

    /// `Σ f(x)` over `xs`, in f32 lanes (so it vectorizes) flushed to f64 every block.
    #[inline(always)]
    fn sum_map(xs: &[f32], f: impl Fn(f32) -> f32) -> f64 {
        sum_zip(xs, xs, |x, _| f(x))
    }

    /// `Σ f(a, b)` over `a` and `b` (of equal length), as [`sum_map`].
    #[inline(always)]
    fn sum_zip(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
        let mut total = 0.0f64;
        for (a, b) in a.chunks(BLOCK).zip(b.chunks(BLOCK)) {
            let (a_lanes, a_rest) = a.as_chunks::<LANES>();
            let (b_lanes, b_rest) = b.as_chunks::<LANES>();
            let mut acc = [0.0f32; LANES];
            for (a, b) in a_lanes.iter().zip(b_lanes) {
                for i in 0..LANES {
                    acc[i] += f(a[i], b[i]);
                }
            }
            let mut s: f32 = acc.iter().sum();
            for (&a, &b) in a_rest.iter().zip(b_rest) {
                s += f(a, b);
            }
            total += f64::from(s);
        }
        total
    }

    /// The `B` planes of each channel, by channel.
    fn planes_by_channel(data: &[f32], c: usize, plane: usize) -> Vec<Vec<&[f32]>> {
        let mut per = vec![Vec::new(); c];
        for (i, p) in data.chunks_exact(plane).enumerate() {
            per[i % c].push(p);
        }
        per
    }

    fn planes_by_channel_mut(data: &mut [f32], c: usize, plane: usize) -> Vec<Vec<&mut [f32]>> {
        let mut per: Vec<Vec<&mut [f32]>> = (0..c).map(|_| Vec::new()).collect();
        for (i, p) in data.chunks_exact_mut(plane).enumerate() {
            per[i % c].push(p);
        }
        per
    }

    use crate::multiversioned;

    // ---- Planes layout: one task per channel. ----

    multiversioned! {
        /// One channel in place: `x ← act((x − mean)·scale + beta)`.
        fn infer_channel<A: Act>(planes: &mut [&mut [f32]], mean: f32, scale: f32, beta: f32) {
            for p in planes {
                for v in p.iter_mut() {
                    *v = A::value((*v - mean) * scale + beta);
                }
            }
        }
    }

    multiversioned! {
        /// One channel of the training forward: its batch mean and biased variance (two passes,
        /// as the composed path: no cancellation when the mean is large against the spread),
        /// then `act(γ·(x − μ)/√(σ² + ε) + β)`.
        fn train_channel<A: Act>(
            xs: &[&[f32]],
            outs: &mut [&mut [f32]],
            gamma: f32,
            beta: f32,
            epsilon: f64,
        ) -> (f32, f32) {
            let n = xs.iter().map(|p| p.len()).sum::<usize>() as f64;
            let mean = (xs.iter().map(|p| sum_map(p, |v| v)).sum::<f64>() / n) as f32;
            let var = (xs
                .iter()
                .map(|p| sum_map(p, |v| (v - mean) * (v - mean)))
                .sum::<f64>()
                / n) as f32;
            let scale = gamma * inv_std(var, epsilon);
            for (xp, op) in xs.iter().zip(outs) {
                for (o, &v) in op.iter_mut().zip(xp.iter()) {
                    *o = A::value((v - mean) * scale + beta);
                }
            }
            (mean, var)
        }
    }

    multiversioned! {
        /// One channel of the training backward (see [`train_backward`]): writes `dx` and
        /// returns `(dγ, dβ)`.
        fn backward_channel<A: Act>(
            xs: &[&[f32]],
            gs: &[&[f32]],
            dxs: &mut [&mut [f32]],
            stats: [f32; 2],
            affine: [f32; 2],
            epsilon: f64,
        ) -> (f32, f32) {
            let ([mean, var], [gamma, beta]) = (stats, affine);
            let n = xs.iter().map(|p| p.len()).sum::<usize>() as f64;
            let inv_std = inv_std(var, epsilon);
            let scale = gamma * inv_std;
            // Pass 1: dz (kept in dx), then its two sums while the plane is in cache (two
            // simple loops vectorize; one loop doing both does not).
            let (mut sum_dz, mut sum_dz_xhat) = (0.0f64, 0.0f64);
            for ((xp, gp), dp) in xs.iter().zip(gs).zip(dxs.iter_mut()) {
                for ((d, &x), &g) in dp.iter_mut().zip(xp.iter()).zip(gp.iter()) {
                    *d = A::grad(g, (x - mean) * scale + beta);
                }
                sum_dz += sum_map(dp, |d| d);
                sum_dz_xhat += sum_zip(dp, xp, |d, x| d * ((x - mean) * inv_std));
            }
            // Pass 2: dx from dz.
            let mean_dz = (sum_dz / n) as f32;
            let mean_dz_xhat = (sum_dz_xhat / n) as f32;
            for (xp, dp) in xs.iter().zip(dxs) {
                for (d, &x) in dp.iter_mut().zip(xp.iter()) {
                    let xhat = (x - mean) * inv_std;
                    *d = scale * (*d - mean_dz - xhat * mean_dz_xhat);
                }
            }
            (sum_dz_xhat as f32, sum_dz as f32)
        }
    }

    // ---- Rows layout `[R, C]`: one task per chunk of rows, vectorized across channels. ----

    /// Rows per task: about 64 KiB of input (in L2 for a chunk's second look), and at most
    /// [`BLOCK`] rows, as the f32 partial sums of the planes layout.
    fn chunk_rows(c: usize) -> usize {
        (16_384 / c).clamp(1, BLOCK)
    }

    /// One chunk's per-channel partial statistics.
    struct ChunkStats {
        rows: usize,
        /// The chunk's own mean (f32, as used for the two sums below).
        mean: Vec<f32>,
        /// `Σ (x − mean)`: not quite 0, as `mean` is rounded; it keeps the combination exact.
        dev: Vec<f32>,
        /// `Σ (x − mean)²`.
        m2: Vec<f32>,
    }

    multiversioned! {
        /// A chunk of rows: per channel its mean, then the sums of deviations from it and of
        /// their squares, in a second look at the chunk (in cache), as the two-pass variance.
        fn rows_chunk_stats(x: &[f32], mean: &mut [f32], dev: &mut [f32], m2: &mut [f32]) {
            let c = mean.len();
            let rows = x.len() / c;
            for row in x.chunks_exact(c) {
                for (s, &v) in mean.iter_mut().zip(row) {
                    *s += v;
                }
            }
            let inv = 1.0 / rows as f32;
            for m in mean.iter_mut() {
                *m *= inv;
            }
            for row in x.chunks_exact(c) {
                for (((d, q), &m), &v) in dev.iter_mut().zip(m2.iter_mut()).zip(mean.iter()).zip(row) {
                    let e = v - m;
                    *d += e;
                    *q += e * e;
                }
            }
        }
    }

    /// Batch mean and biased variance per channel of `x: [R, C]`: the chunks' partial
    /// statistics combined in f64 and in chunk order (`Σ (x − μ)² = Σ_k [m2_k + 2·(m_k − μ)·dev_k
    /// + n_k·(m_k − μ)²]`), so the result is the two-pass one and independent of scheduling.
    fn rows_stats(x: &[f32], c: usize) -> BatchStats {
        let chunks: Vec<ChunkStats> = x
            .par_chunks(chunk_rows(c) * c)
            .map(|chunk| {
                let mut s = ChunkStats {
                    rows: chunk.len() / c,
                    mean: vec![0.0; c],
                    dev: vec![0.0; c],
                    m2: vec![0.0; c],
                };
                rows_chunk_stats(chunk, &mut s.mean, &mut s.dev, &mut s.m2);
                s
            })
            .collect();
        let n = (x.len() / c) as f64;
        let mut mean = vec![0.0f64; c];
        for s in &chunks {
            for ((total, &m), &d) in mean.iter_mut().zip(&s.mean).zip(&s.dev) {
                *total += s.rows as f64 * f64::from(m) + f64::from(d);
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut m2 = vec![0.0f64; c];
        for s in &chunks {
            for ch in 0..c {
                let shift = f64::from(s.mean[ch]) - mean[ch];
                m2[ch] += f64::from(s.m2[ch])
                    + 2.0 * shift * f64::from(s.dev[ch])
                    + s.rows as f64 * shift * shift;
            }
        }
        BatchStats {
            mean: mean.iter().map(|&m| m as f32).collect(),
            var: m2.iter().map(|&q| (q / n).max(0.0) as f32).collect(),
        }
    }

    multiversioned! {
        /// Rows in place: `x ← act((x − mean)·scale + beta)` per channel.
        fn rows_apply_in_place<A: Act>(x: &mut [f32], a: &Affine) {
            let c = a.mean.len();
            let (mean, scale, beta) = (&a.mean[..c], &a.scale[..c], &a.beta[..c]);
            for row in x.chunks_exact_mut(c) {
                for i in 0..c {
                    row[i] = A::value((row[i] - mean[i]) * scale[i] + beta[i]);
                }
            }
        }
    }

    multiversioned! {
        /// Rows: `out ← act((x − mean)·scale + beta)` per channel.
        fn rows_apply<A: Act>(x: &[f32], out: &mut [f32], a: &Affine) {
            let c = a.mean.len();
            let (mean, scale, beta) = (&a.mean[..c], &a.scale[..c], &a.beta[..c]);
            for (o, row) in out.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
                for i in 0..c {
                    o[i] = A::value((row[i] - mean[i]) * scale[i] + beta[i]);
                }
            }
        }
    }

    /// Per-channel coefficients of the rows backward.
    struct RowsBackward {
        /// `z = (x − mean)·scale + beta`, as the forward.
        affine: Affine,
        /// `x̂ = (x − mean)·inv_std`.
        inv_std: Vec<f32>,
    }

    multiversioned! {
        /// A chunk of rows, pass 1 of the backward: `dz = g·act'(z)` into `dz`, and per channel
        /// `Σ dz` and `Σ dz·x̂` added to `sums` (`[2C]`).
        fn rows_backward_dz<A: Act>(
            x: &[f32],
            g: &[f32],
            dz: &mut [f32],
            k: &RowsBackward,
            sums: &mut [f32],
        ) {
            let c = k.inv_std.len();
            let a = &k.affine;
            let (mean, scale, beta) = (&a.mean[..c], &a.scale[..c], &a.beta[..c]);
            let inv_std = &k.inv_std[..c];
            let (sum_dz, sum_dz_xhat) = sums.split_at_mut(c);
            let (sum_dz, sum_dz_xhat) = (&mut sum_dz[..c], &mut sum_dz_xhat[..c]);
            for ((xr, gr), dr) in x
                .chunks_exact(c)
                .zip(g.chunks_exact(c))
                .zip(dz.chunks_exact_mut(c))
            {
                for i in 0..c {
                    let centred = xr[i] - mean[i];
                    let d = A::grad(gr[i], centred * scale[i] + beta[i]);
                    dr[i] = d;
                    sum_dz[i] += d;
                    sum_dz_xhat[i] += d * (centred * inv_std[i]);
                }
            }
        }
    }

    multiversioned! {
        /// A chunk of rows, pass 2 of the backward: `dx = scale·(dz − mean(dz) − x̂·mean(dz·x̂))`
        /// in place over `dz`; `means` is `[mean(dz); mean(dz·x̂)]` (`[2C]`).
        fn rows_backward_dx(x: &[f32], dz: &mut [f32], k: &RowsBackward, means: &[f32]) {
            let c = k.inv_std.len();
            let (mean, scale) = (&k.affine.mean[..c], &k.affine.scale[..c]);
            let inv_std = &k.inv_std[..c];
            let (mean_dz, mean_dz_xhat) = (&means[..c], &means[c..2 * c]);
            for (xr, dr) in x.chunks_exact(c).zip(dz.chunks_exact_mut(c)) {
                for i in 0..c {
                    let xhat = (xr[i] - mean[i]) * inv_std[i];
                    dr[i] = scale[i] * (dr[i] - mean_dz[i] - xhat * mean_dz_xhat[i]);
                }
            }
        }
    }

    // ---- Entry points: the layout is picked from the shape. ----

    /// In place: `x ← act((x − mean)·scale + beta)` per channel of `x: [B, C, P]`.
    pub(crate) fn affine_act_in_place(
        x: &mut [f32],
        [_, c, plane]: [usize; 3],
        a: &Affine,
        act: Activation,
    ) {
        if plane == 1 {
            with_act!(act, A => x
                .par_chunks_mut(chunk_rows(c) * c)
                .for_each(|chunk| rows_apply_in_place::<A>(chunk, a)));
        } else {
            with_act!(act, A => planes_by_channel_mut(x, c, plane)
            .into_par_iter()
            .enumerate()
            .for_each(|(ch, mut planes)| {
                infer_channel::<A>(&mut planes, a.mean[ch], a.scale[ch], a.beta[ch])
            }));
        }
    }

    /// Training forward: batch statistics per channel, then `act(γ·(x − μ)/√(σ² + ε) + β)`.
    pub(crate) fn train_forward(
        x: &[f32],
        [_, c, plane]: [usize; 3],
        p: &NormParams,
    ) -> (Vec<f32>, BatchStats) {
        let mut out = vec![0.0f32; x.len()];
        if plane == 1 {
            let stats = rows_stats(x, c);
            let a = Affine::from_stats(&stats.mean, &stats.var, &p.gamma, &p.beta, p.epsilon);
            let rows = chunk_rows(c) * c;
            with_act!(p.act, A => out
                .par_chunks_mut(rows)
                .zip(x.par_chunks(rows))
                .for_each(|(o, x)| rows_apply::<A>(x, o, &a)));
            return (out, stats);
        }
        let stats: Vec<(f32, f32)> = with_act!(p.act, A => planes_by_channel(x, c, plane)
            .into_par_iter()
            .zip(planes_by_channel_mut(&mut out, c, plane))
            .enumerate()
            .map(|(ch, (xs, mut outs))| {
                train_channel::<A>(&xs, &mut outs, p.gamma[ch], p.beta[ch], p.epsilon)
            })
            .collect());
        let (mean, var) = stats.into_iter().unzip();
        (out, BatchStats { mean, var })
    }

    /// Gradients of [`train_forward`]'s input, `γ` and `β`.
    pub(crate) struct TrainGrads {
        pub x: Vec<f32>,
        pub gamma: Vec<f32>,
        pub beta: Vec<f32>,
    }

    /// With `x̂ = (x − μ)/√(σ² + ε)`, `z = γ·x̂ + β` and `dz = g·act'(z)` (SiLU:
    /// `g·s·(1 + z·(1 − s))`, `s = sigmoid(z)`; ReLU: `g` where `z > 0`, else 0):
    /// `dβ = Σ dz`, `dγ = Σ dz·x̂` and `dx = γ/√(σ² + ε) · (dz − mean(dz) − x̂·mean(dz·x̂))`
    /// (Burn's `batch_norm_train_backward`).
    pub(crate) fn train_backward(
        x: &[f32],
        grad_out: &[f32],
        [_, c, plane]: [usize; 3],
        p: &NormParams,
        stats: &BatchStats,
    ) -> TrainGrads {
        if plane == 1 {
            return rows_backward(x, grad_out, c, p, stats);
        }
        let mut dx = vec![0.0f32; x.len()];
        let sums: Vec<(f32, f32)> = with_act!(p.act, A => planes_by_channel(x, c, plane)
            .into_par_iter()
            .zip(planes_by_channel(grad_out, c, plane))
            .zip(planes_by_channel_mut(&mut dx, c, plane))
            .enumerate()
            .map(|(ch, ((xs, gs), mut dxs))| {
                backward_channel::<A>(
                    &xs,
                    &gs,
                    &mut dxs,
                    [stats.mean[ch], stats.var[ch]],
                    [p.gamma[ch], p.beta[ch]],
                    p.epsilon,
                )
            })
            .collect());
        let (gamma, beta) = sums.into_iter().unzip();
        TrainGrads { x: dx, gamma, beta }
    }

    /// [`train_backward`] for the rows layout: pass 1 per chunk (dz and its partial sums),
    /// the sums combined in f64 and in chunk order, pass 2 per chunk (dx).
    fn rows_backward(
        x: &[f32],
        grad_out: &[f32],
        c: usize,
        p: &NormParams,
        stats: &BatchStats,
    ) -> TrainGrads {
        let k = RowsBackward {
            affine: Affine::from_stats(&stats.mean, &stats.var, &p.gamma, &p.beta, p.epsilon),
            inv_std: stats.var.iter().map(|&v| inv_std(v, p.epsilon)).collect(),
        };
        let rows = chunk_rows(c) * c;
        let mut dx = vec![0.0f32; x.len()];
        let partial: Vec<Vec<f32>> = with_act!(p.act, A => x
            .par_chunks(rows)
            .zip(grad_out.par_chunks(rows))
            .zip(dx.par_chunks_mut(rows))
            .map(|((x, g), dz)| {
                let mut sums = vec![0.0f32; 2 * c];
                rows_backward_dz::<A>(x, g, dz, &k, &mut sums);
                sums
            })
            .collect());
        let mut sums = vec![0.0f64; 2 * c];
        for part in &partial {
            for (total, &s) in sums.iter_mut().zip(part) {
                *total += f64::from(s);
            }
        }
        let n = (x.len() / c) as f64;
        let means: Vec<f32> = sums.iter().map(|&s| (s / n) as f32).collect();
        x.par_chunks(rows)
            .zip(dx.par_chunks_mut(rows))
            .for_each(|(x, dz)| rows_backward_dx(x, dz, &k, &means));
        TrainGrads {
            x: dx,
            gamma: sums[c..].iter().map(|&s| s as f32).collect(),
            beta: sums[..c].iter().map(|&s| s as f32).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isa::{CapGuard, IsaCap, set_isa_cap};
    use burn::module::{Param, RunningState};
    use burn::nn::BatchNormConfig;
    use stalefusion_testkit::uniform;

    /// A batch norm on `device` with seeded `γ`, `β` and running statistics (each call builds
    /// its own running state: clones of one module would share it).
    fn norm(c: usize, seed: u64, device: &Device) -> BatchNorm {
        let mut norm = BatchNormConfig::new(c)
            .with_epsilon(1e-3)
            .with_momentum(0.03)
            .init(device);
        norm.gamma = Param::from_tensor(uniform([c], 0.5, 1.5, seed, device));
        norm.beta = Param::from_tensor(uniform([c], -0.5, 0.5, seed + 1, device));
        norm.running_mean = RunningState::new(uniform([c], -1.0, 1.0, seed + 2, device));
        norm.running_var = RunningState::new(uniform([c], 0.5, 2.0, seed + 3, device));
        norm
    }

    use stalefusion_testkit::assert_close_nonzero as assert_close;

    const ACTS: [Activation; 3] = [Activation::Silu, Activation::Relu, Activation::Identity];

    /// Planes: a plane that is not a multiple of the lane width, one over a block, and a
    /// single-pixel one (which takes the rows layout).
    const SHAPES: [[usize; 4]; 3] = [[3, 5, 5, 7], [2, 4, 40, 41], [4, 3, 1, 1]];

    /// Rows `[R, C]` (the PFN's layout): several chunks with a channel count that is not a
    /// multiple of the lane width, a ragged last chunk, and a single chunk.
    const ROWS: [[usize; 2]; 3] = [[2500, 7], [1100, 32], [37, 16]];

    #[test]
    fn the_environment_cannot_select_the_wrong_result_path() {
        assert_eq!(PATH.parse("composed"), 1);
        // `skip` is not a name: a run with STALEFUSION_NORM_ACT=skip gets the default.
        assert_eq!(PATH.parse("skip"), 0);
    }

    #[test]
    fn exp_is_within_a_few_ulp_of_std() {
        let mut worst = 0.0f32;
        // Up to the clamp at 88 (beyond it the result saturates on purpose).
        for i in 0..349_990 {
            let x = -87.0 + i as f32 * 5e-4;
            let (a, b) = (kernel::exp(x), x.exp());
            worst = worst.max(((a - b) / b).abs());
        }
        assert!(worst < 4e-7, "max relative error {worst}");
        assert!(kernel::exp(f32::NAN).is_nan());
        let tiny = kernel::sigmoid(-1e4);
        assert!((0.0..1e-37).contains(&tiny), "sigmoid(-1e4) = {tiny}");
        assert_eq!(kernel::sigmoid(1e4), 1.0);
    }

    /// The AVX-512, AVX2 and baseline builds of the kernels agree, for every activation and
    /// both layouts. The source fixes the summation order (explicit f32 lanes flushed to f64),
    /// so the versions give the same bits where the compiler keeps that order; the bar is the
    /// composed ops' tolerance, which any correct version meets. Other tests running meanwhile
    /// may pick up the cap: every version is correct, which is the point.
    #[test]
    fn every_instruction_set_gives_the_same_result() {
        let device = Device::flex();
        let _restore = CapGuard::new();
        let data = |len: usize, lo, hi, seed| {
            uniform([len], lo, hi, seed, &device)
                .into_data()
                .try_into_vec::<f32>()
                .expect("f32")
        };
        for dims in [[3, 4, 13 * 37], [1300, 12, 1]] {
            let [b, c, plane] = dims;
            let len = b * c * plane;
            let (x, g) = (data(len, -2.0, 3.0, 1), data(len, -1.0, 1.0, 2));
            for act in ACTS {
                let p = kernel::NormParams {
                    gamma: data(c, 0.5, 1.5, 3),
                    beta: data(c, -0.5, 0.5, 4),
                    epsilon: 1e-3,
                    act,
                };
                let run = |cap: IsaCap| {
                    set_isa_cap(cap);
                    let (out, stats) = kernel::train_forward(&x, dims, &p);
                    let grads = kernel::train_backward(&x, &g, dims, &p, &stats);
                    let mut inferred = x.clone();
                    let affine = kernel::Affine::from_stats(
                        &stats.mean,
                        &stats.var,
                        &p.gamma,
                        &p.beta,
                        p.epsilon,
                    );
                    kernel::affine_act_in_place(&mut inferred, dims, &affine, act);
                    [
                        out,
                        inferred,
                        grads.x,
                        grads.gamma,
                        grads.beta,
                        stats.mean,
                        stats.var,
                    ]
                };
                let baseline = run(IsaCap::Baseline);
                for cap in [IsaCap::Avx2, IsaCap::Best] {
                    for (i, (a, b)) in run(cap).into_iter().zip(&baseline).enumerate() {
                        let len = a.len();
                        assert_close(
                            &format!("{act:?} {dims:?} cap {cap:?}, output {i}"),
                            TensorData::new(a, [len]),
                            TensorData::new(b.clone(), [len]),
                            1e-5,
                        );
                    }
                }
            }
        }
    }

    fn check_inference<const D: usize>(shapes: &[[usize; D]], act: Activation) {
        let device = Device::flex();
        for (i, &shape) in shapes.iter().enumerate() {
            let seed = 10 * i as u64;
            let norm = norm(shape[1], seed, &device);
            let x = uniform(shape, -3.0, 4.0, seed + 5, &device);
            let fused = try_batch_norm_act_fused(&norm, x.clone(), act).expect("fused applies");
            let composed = batch_norm_act_composed(&norm, x.clone(), act);
            let what = format!("inference {act:?} {shape:?}");
            assert_close(&what, fused.into_data(), composed.into_data(), 1e-5);
            // The caller's handle is still alive here: the op must not write into it.
            let before = x.to_data();
            let _ = batch_norm_act_fused(&norm, x.clone(), act);
            assert_eq!(x.into_data(), before);
        }
    }

    #[test]
    fn inference_matches_composed() {
        for act in ACTS {
            check_inference(&SHAPES, act);
            check_inference(&ROWS, act);
        }
    }

    /// The `batch_norm_silu*` wrappers are the SiLU case of `batch_norm_act*`.
    #[test]
    fn silu_wrappers_match_the_general_op() {
        // Compared bit for bit: one instruction set throughout (see `CapGuard`).
        let _cap = CapGuard::new();
        let device = Device::flex();
        let norm = norm(5, 1, &device);
        let x = uniform([3, 5, 5, 7], -3.0, 4.0, 2, &device);
        let general = batch_norm_act_fused(&norm, x.clone(), Activation::Silu).into_data();
        assert_eq!(batch_norm_silu_fused(&norm, x.clone()).into_data(), general);
        assert_eq!(
            try_batch_norm_silu_fused(&norm, x.clone())
                .expect("fused applies")
                .into_data(),
            general
        );
        assert_close(
            "silu composed",
            batch_norm_silu_composed(&norm, x.clone()).into_data(),
            batch_norm_act_composed(&norm, x, Activation::Silu).into_data(),
            0.0,
        );
    }

    /// Forward values, running statistics and the gradients of the input, `γ` and `β` under
    /// autodiff on `device`, for a weighted-sum loss and a plain sum (whose output gradient
    /// is a broadcast, not a contiguous buffer).
    fn check_training<const D: usize>(device: &Device, shapes: &[[usize; D]], act: Activation) {
        for (i, &shape) in shapes.iter().enumerate() {
            for weighted in [true, false] {
                let seed = 100 + 10 * i as u64;
                let x = uniform(shape, -2.0, 5.0, seed + 5, device);
                let w = uniform(shape, -1.0, 1.0, seed + 6, device);
                let run = |fused: bool| {
                    let norm = norm(shape[1], seed, device);
                    let x = x.clone().require_grad();
                    let out = if fused {
                        try_batch_norm_act_fused(&norm, x.clone(), act).expect("fused applies")
                    } else {
                        batch_norm_act_composed(&norm, x.clone(), act)
                    };
                    let loss = if weighted {
                        (out.clone() * w.clone()).sum()
                    } else {
                        out.clone().sum()
                    };
                    let grads = loss.backward();
                    let grad = |t: Tensor<1>| t.grad(&grads).expect("a gradient").into_data();
                    (
                        out.into_data(),
                        x.grad(&grads).expect("input gradient").into_data(),
                        grad(norm.gamma.val()),
                        grad(norm.beta.val()),
                        norm.running_mean.value().into_data(),
                        norm.running_var.value().into_data(),
                    )
                };
                let (f, c) = (run(true), run(false));
                let what = |s: &str| format!("{s} {act:?} {shape:?} weighted={weighted}");
                assert_close(&what("forward"), f.0, c.0, 1e-5);
                // With the identity and a plain sum, dx and dγ = Σ x̂ are zero up to rounding on
                // either path: nothing to compare.
                if weighted || act != Activation::Identity {
                    assert_close(&what("grad input"), f.1, c.1, 1e-4);
                    assert_close(&what("grad gamma"), f.2, c.2, 1e-4);
                }
                assert_close(&what("grad beta"), f.3, c.3, 1e-4);
                assert_close(&what("running mean"), f.4, c.4, 1e-5);
                assert_close(&what("running var"), f.5, c.5, 1e-5);
            }
        }
    }

    #[test]
    fn training_matches_composed_under_autodiff() {
        let device = Device::flex().autodiff();
        for act in ACTS {
            check_training(&device, &SHAPES, act);
            check_training(&device, &ROWS, act);
        }
    }

    #[test]
    fn training_matches_composed_with_checkpointing() {
        let device = Device::flex().autodiff().gradient_checkpointing();
        for act in [Activation::Silu, Activation::Relu] {
            check_training(&device, &SHAPES, act);
            check_training(&device, &ROWS[1..], act);
        }
    }

    #[test]
    fn repeated_training_steps_keep_running_stats_equal() {
        let device = Device::flex().autodiff();
        let value = |s: &RunningState<Tensor<1>>| s.value_sync().into_data();
        let check = |what: &str, fused: &BatchNorm, composed: &BatchNorm| {
            assert_close(
                &format!("{what} running mean"),
                value(&fused.running_mean),
                value(&composed.running_mean),
                1e-5,
            );
            assert_close(
                &format!("{what} running var"),
                value(&fused.running_var),
                value(&composed.running_var),
                1e-5,
            );
        };
        let (fused, composed) = (norm(6, 7, &device), norm(6, 7, &device));
        for step in 0..3 {
            let x = uniform([2, 6, 9, 11], -1.0, 3.0, 50 + step, &device);
            let _ = batch_norm_silu_fused(&fused, x.clone());
            let _ = batch_norm_silu_composed(&composed, x);
        }
        check("planes", &fused, &composed);
        let (fused, composed) = (norm(6, 8, &device), norm(6, 8, &device));
        for step in 0..3 {
            // A large mean against the spread: the chunked variance must not cancel.
            let x = uniform([3000, 6], 40.0, 44.0, 60 + step, &device);
            let _ = batch_norm_act_fused(&fused, x.clone(), Activation::Relu);
            let _ = batch_norm_act_composed(&composed, x, Activation::Relu);
        }
        check("rows", &fused, &composed);
    }

    /// Where the pre-activation is exactly 0 (`γ = β = 0` on one channel) the ReLU output and
    /// its gradient are 0, on both paths; the other channels are unaffected.
    #[test]
    fn relu_gradient_at_zero_is_zero() {
        let device = Device::flex().autodiff();
        let zero_first = |t: Tensor<1>| {
            let c = t.dims()[0];
            let keep = Tensor::<1>::from_data(
                TensorData::new((0..c).map(|i| f32::from(i > 0)).collect(), [c]),
                &t.device(),
            );
            Param::from_tensor((t * keep).detach())
        };
        for shape in [[2, 4, 6, 5], [3, 4, 1, 1]] {
            let x = uniform(shape, -1.0, 1.0, 70, &device);
            let w = uniform(shape, -1.0, 1.0, 71, &device);
            let run = |fused: bool| {
                let mut norm = norm(4, 72, &device);
                norm.gamma = zero_first(norm.gamma.val());
                norm.beta = zero_first(norm.beta.val());
                let x = x.clone().require_grad();
                let out = if fused {
                    batch_norm_act_fused(&norm, x.clone(), Activation::Relu)
                } else {
                    batch_norm_act_composed(&norm, x.clone(), Activation::Relu)
                };
                let grads = (out.clone() * w.clone()).sum().backward();
                let first = |t: Tensor<4>| t.slice([0..shape[0], 0..1]).into_data();
                let grad_x = x.grad(&grads).expect("input gradient");
                let grad_beta = norm.beta.val().grad(&grads).expect("beta gradient");
                (
                    first(out),
                    grad_x.clone().into_data(),
                    grad_beta.clone().narrow(0, 0, 1).into_data(),
                    grad_beta.into_data(),
                )
            };
            let (f, c) = (run(true), run(false));
            for (what, t) in [("output", &f.0), ("dβ", &f.2)] {
                let values = t.try_to_vec::<f32>().expect("f32");
                assert!(values.iter().all(|&v| v == 0.0), "{what}: {values:?}");
            }
            assert_eq!(f.0, c.0);
            assert_eq!(f.2, c.2);
            assert_close("grad input", f.1, c.1, 1e-4);
            assert_close("grad beta", f.3, c.3, 1e-4);
        }
    }

    /// A frozen batch norm on the autodiff device uses the running statistics and must pass
    /// gradients to `γ` and `β`: the fused op declines, the dispatcher composes.
    #[test]
    fn frozen_norm_under_autodiff_falls_back() {
        let device = Device::flex().autodiff();
        let mut frozen = norm(4, 3, &device);
        frozen.training = Param::from_bool(false);
        let x = uniform([2, 4, 3, 5], -1.0, 1.0, 4, &device);
        for act in ACTS {
            assert!(try_batch_norm_act_fused(&frozen, x.clone(), act).is_err());
            let composed = batch_norm_act_composed(&frozen, x.clone(), act);
            assert_close(
                "frozen",
                batch_norm_act(&frozen, x.clone(), act).into_data(),
                composed.into_data(),
                0.0,
            );
        }
    }

    /// `f64` tensors (here on Flex) are not for the fused op; the dispatcher composes.
    #[test]
    fn f64_falls_back_to_composed() {
        let device = Device::flex();
        let to_f64 = |t: Tensor<1>| t.cast(DType::F64);
        let mut norm = norm(3, 9, &device);
        norm.gamma = Param::from_tensor(to_f64(norm.gamma.val()));
        norm.beta = Param::from_tensor(to_f64(norm.beta.val()));
        norm.running_mean = RunningState::new(to_f64(norm.running_mean.value()));
        norm.running_var = RunningState::new(to_f64(norm.running_var.value()));
        let x = uniform([2, 3, 4, 4], -1.0, 1.0, 8, &device).cast(DType::F64);
        let x = match try_batch_norm_silu_fused(&norm, x) {
            Ok(_) => panic!("the fused op ran on f64"),
            Err(x) => *x,
        };
        let out = batch_norm_silu(&norm, x.clone());
        assert_eq!(out.dtype(), DType::F64);
        assert_close(
            "f64",
            out.into_data(),
            batch_norm_silu_composed(&norm, x).into_data(),
            0.0,
        );
    }
}
