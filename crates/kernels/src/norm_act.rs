//! Batch norm + SiLU of YOLOX's `BaseConv` fused into one op on Flex.
//!
//! Composed, the block after the convolution is a batch norm (in training: mean, centred
//! square, variance, normalize, scale, shift — a handful of full-tensor ops, with copies for
//! the channel-first reductions) and a SiLU (`x · sigmoid(x)`: two more), each a full pass
//! over the activation, mostly single-threaded on Flex. Fused it is:
//!
//! - **training** (autodiff device, [`BatchNorm::training`] enabled): per channel, one pass for
//!   the batch mean, one for the biased variance and one writing `silu(γ·x̂ + β)`; registered
//!   with burn-autodiff as ONE graph node whose hand-written backward gives the gradients of
//!   the input, `γ` and `β` in two passes. Running statistics are updated exactly as
//!   [`BatchNorm::forward`] does.
//! - **inference** (otherwise): `silu((x − μ)·γ/√(σ² + ε) + β)` with the running statistics,
//!   in place over the convolution's output (one pass, no allocation).
//!
//! Work is split over channels with rayon (one channel's planes stay in L2 between its passes).
//! The sigmoid uses a branch-free `exp` within a few ulp of `f32::exp`, so the loops vectorize;
//! they are compiled for AVX-512F, AVX2 and the baseline, and the best one the CPU has runs.
//! The fused op runs where the input, `γ` and `β` are `f32` Flex tensors (plain or under
//! autodiff); on every other backend or dtype, and for frozen batch norms under autodiff,
//! [`batch_norm_silu`] runs the composed Burn ops ([`batch_norm_silu_composed`]).
//!
//! The path can be forced for benchmarking with [`set_norm_act_path`] or the environment
//! variable `STALEFUSION_NORM_ACT` (`fused`, `composed` or `skip`), read once.

use std::sync::atomic::{AtomicU8, Ordering};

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

/// Which implementation [`batch_norm_silu`] (and so every YOLOX `BaseConv`) uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormActPath {
    /// The fused Flex op where it applies, the composed ops elsewhere (the default).
    Fused,
    /// Always the composed Burn ops: the reference, and the "before" of benchmarks.
    Composed,
    /// No batch norm and no activation at all: the convolution's output is returned as is.
    /// For benchmarking only (measuring the convolutions alone); the results are wrong.
    Skip,
}

/// 0: not read yet; otherwise a [`NormActPath::code`].
static PATH: AtomicU8 = AtomicU8::new(0);

impl NormActPath {
    fn code(self) -> u8 {
        match self {
            NormActPath::Fused => 1,
            NormActPath::Composed => 2,
            NormActPath::Skip => 3,
        }
    }

    fn from_env() -> Self {
        match std::env::var("STALEFUSION_NORM_ACT") {
            Err(_) => NormActPath::Fused,
            Ok(v) => match v.trim().to_ascii_lowercase().as_str() {
                "" | "fused" => NormActPath::Fused,
                "composed" => NormActPath::Composed,
                "skip" => NormActPath::Skip,
                other => {
                    // A benchmarking switch: say so rather than fail a run over a typo.
                    eprintln!(
                        "STALEFUSION_NORM_ACT={other:?} is not fused, composed or skip; using fused"
                    );
                    NormActPath::Fused
                }
            },
        }
    }
}

/// The path in use: the last [`set_norm_act_path`], else `STALEFUSION_NORM_ACT` (`fused`,
/// `composed` or `skip`; read on first use), else [`NormActPath::Fused`].
pub fn norm_act_path() -> NormActPath {
    match PATH.load(Ordering::Relaxed) {
        1 => NormActPath::Fused,
        2 => NormActPath::Composed,
        3 => NormActPath::Skip,
        _ => {
            let path = NormActPath::from_env();
            // A concurrent `set_norm_act_path` wins over the environment.
            let _ = PATH.compare_exchange(0, path.code(), Ordering::Relaxed, Ordering::Relaxed);
            norm_act_path()
        }
    }
}

/// Forces the path of every [`batch_norm_silu`] in the process (a benchmarking switch).
pub fn set_norm_act_path(path: NormActPath) {
    PATH.store(path.code(), Ordering::Relaxed);
}

/// `silu(batch_norm(x))` for `x: [B, C, ...]`, exactly as `SiLU::forward(norm.forward(x))`
/// (training behaviour, running-statistic updates and gradients included), by the fused op
/// where it applies and the composed ops elsewhere; see the [module docs](self).
pub fn batch_norm_silu<const D: usize>(norm: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    match norm_act_path() {
        NormActPath::Fused => try_batch_norm_silu_fused(norm, x)
            .unwrap_or_else(|x| batch_norm_silu_composed(norm, *x)),
        NormActPath::Composed => batch_norm_silu_composed(norm, x),
        NormActPath::Skip => x,
    }
}

/// The composed reference: Burn's [`BatchNorm::forward`] then [`SiLU::forward`].
pub fn batch_norm_silu_composed<const D: usize>(norm: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    SiLU::new().forward(norm.forward(x))
}

/// The fused op.
///
/// # Panics
/// If it does not apply (see [`try_batch_norm_silu_fused`]).
pub fn batch_norm_silu_fused<const D: usize>(norm: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    try_batch_norm_silu_fused(norm, x).unwrap_or_else(|_| {
        panic!(
            "batch_norm_silu_fused: needs f32 tensors on Flex \
             (and no frozen batch norm under autodiff)"
        )
    })
}

/// The fused op, or the input back (boxed: it is large) when it does not apply: a tensor not
/// on Flex, not `f32`, of rank < 2 or empty; autodiff contexts that disagree; or inference on
/// an autodiff device (a frozen batch norm, whose `γ`/`β` may still need gradients).
pub fn try_batch_norm_silu_fused<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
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
        train(norm, x, gamma, beta)
    } else {
        inference(norm, x, &gamma, &beta)
    }
}

fn autodiff_context<const D: usize>(tensor: &Tensor<D>) -> DispatchAutodiffContext {
    tensor.clone().into_dispatch().autodiff
}

fn as_flex<const D: usize>(tensor: &Tensor<D>) -> Option<FlexTensor> {
    tensor.clone().try_into_primitive::<Flex>().ok()
}

type AdTensor<C> = burn::backend::tensor::FloatTensor<Autodiff<Flex, C>>;

/// The autodiff primitive of a tensor; a plain Flex tensor becomes an untracked constant.
fn as_autodiff<const D: usize, C>(tensor: &Tensor<D>) -> Option<AdTensor<C>>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    tensor
        .clone()
        .try_into_primitive::<Autodiff<Flex, C>>()
        .ok()
        .or_else(|| as_flex(tensor).map(AdTensor::<C>::new))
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
    // Drop the caller's handle so a fresh convolution output is uniquely owned: then the op
    // writes in place instead of allocating.
    drop(x);
    let shape = TensorMetadata::shape(&flex);
    let [b, c, plane] = split_dims(shape.dims::<D>());
    let mut flex = owned_contiguous(flex);
    match flex.try_storage_mut::<f32>() {
        Some(data) if data.len() == b * c * plane => {
            kernel::affine_silu_in_place(data, c, plane, &affine)
        }
        _ => {
            let src = flex.to_contiguous();
            let mut data = slice(&src).to_vec();
            kernel::affine_silu_in_place(&mut data, c, plane, &affine);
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

/// `[B, C, rest...]` as `[B, C, Π rest]`.
fn split_dims<const D: usize>(dims: [usize; D]) -> [usize; 3] {
    [dims[0], dims[1], dims[2..].iter().product()]
}

fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>()
        .expect("batch_norm_silu: a contiguous f32 tensor")
}

fn train<const D: usize>(
    norm: &BatchNorm,
    x: Tensor<D>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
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
            train_autodiff::<D, NoCheckpointing>(&x, &gamma, &beta, norm.epsilon)
        }
        Some(GradientCheckpointingStrategy::Balanced) => {
            train_autodiff::<D, BalancedCheckpointing>(&x, &gamma, &beta, norm.epsilon)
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
) -> Option<(Tensor<D>, kernel::BatchStats)>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let (x, x_node) = as_autodiff::<D, C>(x)?.into_parts();
    let (gamma, gamma_node) = as_autodiff::<1, C>(gamma)?.into_parts();
    let (beta, beta_node) = as_autodiff::<1, C>(beta)?.into_parts();
    let (gamma, beta) = (values(&gamma)?, values(&beta)?);
    let shape = TensorMetadata::shape(&x);
    let [b, c, plane] = split_dims(shape.dims::<D>());
    let x = x.to_contiguous();
    let (out, stats) = kernel::train_forward(slice(&x), [b, c, plane], &gamma, &beta, epsilon);
    let out = FlexTensor::from_data(TensorData::new(out, shape));
    let out = match BatchNormSiluBackward
        .prepare::<C>([x_node, gamma_node, beta_node])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(
            Saved {
                x,
                gamma,
                beta,
                mean: stats.mean.clone(),
                var: stats.var.clone(),
                epsilon,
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
struct BatchNormSiluBackward;

/// What the backward needs: the input (an O(1) clone of its Flex buffer), the affine
/// parameters and the batch statistics; everything else is recomputed.
#[derive(Clone, Debug)]
struct Saved {
    x: FlexTensor,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    mean: Vec<f32>,
    var: Vec<f32>,
    epsilon: f64,
}

impl Backward<Flex, 3> for BatchNormSiluBackward {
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
        let c = s.gamma.len();
        let plane = shape.num_elements() / (shape[0] * c);
        let g = kernel::train_backward(
            slice(&s.x),
            slice(&grad_out),
            [shape[0], c, plane],
            &s.gamma,
            &s.beta,
            &kernel::BatchStats {
                mean: s.mean,
                var: s.var,
            },
            s.epsilon,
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
/// spatial dimensions).
pub(crate) mod kernel {
    use super::*;

    /// Per-channel batch mean and biased (population) variance, as `batch_norm_train`.
    #[derive(Clone, Debug)]
    pub(crate) struct BatchStats {
        pub mean: Vec<f32>,
        pub var: Vec<f32>,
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

    /// Caps the instruction set of the multiversioned kernels, so tests can run every
    /// version: 0 the best the CPU has, 1 at most AVX2, 2 the baseline.
    #[cfg(test)]
    pub(crate) static ISA_CAP: AtomicU8 = AtomicU8::new(0);

    #[inline(always)]
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))] // only x86-64 has versions
    fn isa_cap() -> u8 {
        #[cfg(test)]
        return ISA_CAP.load(Ordering::Relaxed);
        #[cfg(not(test))]
        0
    }

    /// Defines `fn $name` whose body is compiled three times — for AVX-512F, for AVX2 and for
    /// the baseline target — and runs the best one the CPU has. The loops are written to
    /// auto-vectorize; the x86-64 baseline only has 4-wide SSE2.
    macro_rules! multiversioned {
        ($(#[$meta:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
            $(#[$meta])*
            fn $name($($arg: $ty),*) $(-> $ret)? {
                #[inline(always)]
                fn generic($($arg: $ty),*) $(-> $ret)? $body
                #[cfg(target_arch = "x86_64")]
                {
                    let cap = isa_cap();
                    #[target_feature(enable = "avx512f")]
                    fn avx512($($arg: $ty),*) $(-> $ret)? {
                        generic($($arg),*)
                    }
                    #[target_feature(enable = "avx2")]
                    fn avx2($($arg: $ty),*) $(-> $ret)? {
                        generic($($arg),*)
                    }
                    if cap < 1 && std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: the CPU has AVX-512F, checked just above.
                        return unsafe { avx512($($arg),*) };
                    }
                    if cap < 2 && std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: the CPU has AVX2, checked just above.
                        return unsafe { avx2($($arg),*) };
                    }
                }
                generic($($arg),*)
            }
        };
    }

    multiversioned! {
        /// One channel in place: `x ← silu((x − mean)·scale + beta)`.
        fn infer_channel(planes: &mut [&mut [f32]], mean: f32, scale: f32, beta: f32) {
            for p in planes {
                for v in p.iter_mut() {
                    let z = (*v - mean) * scale + beta;
                    *v = z * sigmoid(z);
                }
            }
        }
    }

    multiversioned! {
        /// One channel of the training forward: its batch mean and biased variance (two passes,
        /// as the composed path: no cancellation when the mean is large against the spread),
        /// then `silu(γ·(x − μ)/√(σ² + ε) + β)`.
        fn train_channel(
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
                    let z = (v - mean) * scale + beta;
                    *o = z * sigmoid(z);
                }
            }
            (mean, var)
        }
    }

    multiversioned! {
        /// One channel of the training backward (see [`train_backward`]): writes `dx` and
        /// returns `(dγ, dβ)`.
        fn backward_channel(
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
                    let z = (x - mean) * scale + beta;
                    let s = sigmoid(z);
                    *d = g * s * (1.0 + z * (1.0 - s));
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

    /// In place: `x ← silu((x − mean)·scale + beta)` per channel.
    pub(crate) fn affine_silu_in_place(x: &mut [f32], c: usize, plane: usize, a: &Affine) {
        planes_by_channel_mut(x, c, plane)
            .into_par_iter()
            .enumerate()
            .for_each(|(ch, mut planes)| {
                infer_channel(&mut planes, a.mean[ch], a.scale[ch], a.beta[ch])
            });
    }

    /// Training forward: batch statistics per channel, then `silu(γ·(x − μ)/√(σ² + ε) + β)`.
    pub(crate) fn train_forward(
        x: &[f32],
        [_, c, plane]: [usize; 3],
        gamma: &[f32],
        beta: &[f32],
        epsilon: f64,
    ) -> (Vec<f32>, BatchStats) {
        let mut out = vec![0.0f32; x.len()];
        let stats: Vec<(f32, f32)> = planes_by_channel(x, c, plane)
            .into_par_iter()
            .zip(planes_by_channel_mut(&mut out, c, plane))
            .enumerate()
            .map(|(ch, (xs, mut outs))| train_channel(&xs, &mut outs, gamma[ch], beta[ch], epsilon))
            .collect();
        let (mean, var) = stats.into_iter().unzip();
        (out, BatchStats { mean, var })
    }

    /// Gradients of [`train_forward`]'s input, `γ` and `β`.
    pub(crate) struct TrainGrads {
        pub x: Vec<f32>,
        pub gamma: Vec<f32>,
        pub beta: Vec<f32>,
    }

    /// With `x̂ = (x − μ)/√(σ² + ε)`, `z = γ·x̂ + β` and `dz = g·s·(1 + z·(1 − s))`
    /// (`s = sigmoid(z)`, the SiLU derivative): `dβ = Σ dz`, `dγ = Σ dz·x̂` and
    /// `dx = γ/√(σ² + ε) · (dz − mean(dz) − x̂·mean(dz·x̂))` (Burn's `batch_norm_train_backward`).
    pub(crate) fn train_backward(
        x: &[f32],
        grad_out: &[f32],
        [_, c, plane]: [usize; 3],
        gamma: &[f32],
        beta: &[f32],
        stats: &BatchStats,
        epsilon: f64,
    ) -> TrainGrads {
        let mut dx = vec![0.0f32; x.len()];
        let sums: Vec<(f32, f32)> = planes_by_channel(x, c, plane)
            .into_par_iter()
            .zip(planes_by_channel(grad_out, c, plane))
            .zip(planes_by_channel_mut(&mut dx, c, plane))
            .enumerate()
            .map(|(ch, ((xs, gs), mut dxs))| {
                backward_channel(
                    &xs,
                    &gs,
                    &mut dxs,
                    [stats.mean[ch], stats.var[ch]],
                    [gamma[ch], beta[ch]],
                    epsilon,
                )
            })
            .collect();
        let (gamma, beta) = sums.into_iter().unzip();
        TrainGrads { x: dx, gamma, beta }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_testkit::uniform;
    use burn::module::{Param, RunningState};
    use burn::nn::BatchNormConfig;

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

    /// `max |a − b| ≤ tol · max(1, max |b|)`, and `a` not all zero.
    fn assert_close(what: &str, a: TensorData, b: TensorData, tol: f32) {
        assert_eq!(a.shape(), b.shape(), "{what}: shapes");
        let a = a.convert::<f32>().try_into_vec::<f32>().expect("f32 data");
        let b = b.convert::<f32>().try_into_vec::<f32>().expect("f32 data");
        let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst <= tol * scale,
            "{what}: max |fused − composed| = {worst} (scale {scale})"
        );
        assert!(a.iter().any(|x| *x != 0.0), "{what}: all zero");
    }

    /// Shapes with a plane that is not a multiple of the lane width, one over a block, and a
    /// single-pixel one.
    const SHAPES: [[usize; 4]; 3] = [[3, 5, 5, 7], [2, 4, 40, 41], [4, 3, 1, 1]];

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

    /// The AVX-512, AVX2 and baseline builds of the kernels agree (only the summation
    /// order differs). Other tests running meanwhile may pick up the cap: every version is
    /// correct, which is the point.
    #[test]
    fn every_instruction_set_gives_the_same_result() {
        let device = Device::flex();
        let data = |shape: [usize; 4], lo, hi, seed| {
            uniform(shape, lo, hi, seed, &device)
                .into_data()
                .try_into_vec::<f32>()
                .expect("f32")
        };
        let dims @ [b, c, h, w] = [3, 4, 13, 37];
        let (x, g) = (data(dims, -2.0, 3.0, 1), data(dims, -1.0, 1.0, 2));
        let gamma = data([1, 1, 1, c], 0.5, 1.5, 3);
        let beta = data([1, 1, 1, c], -0.5, 0.5, 4);
        let run = |cap: u8| {
            kernel::ISA_CAP.store(cap, Ordering::Relaxed);
            let shape = [b, c, h * w];
            let (out, stats) = kernel::train_forward(&x, shape, &gamma, &beta, 1e-3);
            let grads = kernel::train_backward(&x, &g, shape, &gamma, &beta, &stats, 1e-3);
            let mut inferred = x.clone();
            let affine = kernel::Affine::from_stats(&stats.mean, &stats.var, &gamma, &beta, 1e-3);
            kernel::affine_silu_in_place(&mut inferred, c, h * w, &affine);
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
        let baseline = run(2);
        for cap in [1, 0] {
            for (i, (a, b)) in run(cap).into_iter().zip(&baseline).enumerate() {
                let len = a.len();
                assert_close(
                    &format!("cap {cap}, output {i}"),
                    TensorData::new(a, [len]),
                    TensorData::new(b.clone(), [len]),
                    1e-5,
                );
            }
        }
        kernel::ISA_CAP.store(0, Ordering::Relaxed);
    }

    #[test]
    fn inference_matches_composed() {
        let device = Device::flex();
        for (i, shape) in SHAPES.into_iter().enumerate() {
            let seed = 10 * i as u64;
            let norm = norm(shape[1], seed, &device);
            let x = uniform(shape, -3.0, 4.0, seed + 5, &device);
            let fused = try_batch_norm_silu_fused(&norm, x.clone()).expect("fused applies");
            let composed = batch_norm_silu_composed(&norm, x.clone());
            assert_close("inference", fused.into_data(), composed.into_data(), 1e-5);
            // The caller's handle is still alive here: the op must not write into it.
            let before = x.to_data();
            let _ = batch_norm_silu_fused(&norm, x.clone());
            assert_eq!(x.into_data(), before);
        }
    }

    /// Forward values, running statistics and the gradients of the input, `γ` and `β` under
    /// autodiff on `device`, for a weighted-sum loss and a plain sum (whose output gradient
    /// is a broadcast, not a contiguous buffer).
    fn check_training(device: &Device) {
        for (i, shape) in SHAPES.into_iter().enumerate() {
            for weighted in [true, false] {
                let seed = 100 + 10 * i as u64;
                let x = uniform(shape, -2.0, 5.0, seed + 5, device);
                let w = uniform(shape, -1.0, 1.0, seed + 6, device);
                let run = |fused: bool| {
                    let norm = norm(shape[1], seed, device);
                    let x = x.clone().require_grad();
                    let out = if fused {
                        try_batch_norm_silu_fused(&norm, x.clone()).expect("fused applies")
                    } else {
                        batch_norm_silu_composed(&norm, x.clone())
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
                let what = |s: &str| format!("{s} {shape:?} weighted={weighted}");
                assert_close(&what("forward"), f.0, c.0, 1e-5);
                assert_close(&what("grad input"), f.1, c.1, 1e-4);
                assert_close(&what("grad gamma"), f.2, c.2, 1e-4);
                assert_close(&what("grad beta"), f.3, c.3, 1e-4);
                assert_close(&what("running mean"), f.4, c.4, 1e-5);
                assert_close(&what("running var"), f.5, c.5, 1e-5);
            }
        }
    }

    #[test]
    fn training_matches_composed_under_autodiff() {
        check_training(&Device::flex().autodiff());
    }

    #[test]
    fn training_matches_composed_with_checkpointing() {
        check_training(&Device::flex().autodiff().gradient_checkpointing());
    }

    #[test]
    fn repeated_training_steps_keep_running_stats_equal() {
        let device = Device::flex().autodiff();
        let (fused, composed) = (norm(6, 7, &device), norm(6, 7, &device));
        for step in 0..3 {
            let x = uniform([2, 6, 9, 11], -1.0, 3.0, 50 + step, &device);
            let _ = batch_norm_silu_fused(&fused, x.clone());
            let _ = batch_norm_silu_composed(&composed, x);
        }
        let value = |s: &RunningState<Tensor<1>>| s.value_sync().into_data();
        assert_close(
            "running mean",
            value(&fused.running_mean),
            value(&composed.running_mean),
            1e-5,
        );
        assert_close(
            "running var",
            value(&fused.running_var),
            value(&composed.running_var),
            1e-5,
        );
    }

    /// A frozen batch norm on the autodiff device uses the running statistics and must pass
    /// gradients to `γ` and `β`: the fused op declines, the dispatcher composes.
    #[test]
    fn frozen_norm_under_autodiff_falls_back() {
        let device = Device::flex().autodiff();
        let mut frozen = norm(4, 3, &device);
        frozen.training = Param::from_bool(false);
        let x = uniform([2, 4, 3, 5], -1.0, 1.0, 4, &device);
        assert!(try_batch_norm_silu_fused(&frozen, x.clone()).is_err());
        let composed = batch_norm_silu_composed(&frozen, x.clone());
        assert_close(
            "frozen",
            batch_norm_silu(&frozen, x).into_data(),
            composed.into_data(),
            0.0,
        );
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
