//! One Pillar Feature Net layer and the masked max over the points of a pillar.

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, Relu};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};
use rayon::prelude::*;
use stalefusion_kernels::flex::as_flex;
use stalefusion_kernels::norm_act::{Activation, batch_norm_act};

/// Value written into padded points before the max over a pillar, so they can never win
/// against a real point (a PFN output is finite and far above it).
const PAD_VALUE: f32 = -1.0e9;

/// Configuration of a [`PfnLayer`].
#[derive(Config, Debug)]
pub struct PfnLayerConfig {
    /// Features per input point.
    pub in_features: usize,
    /// Features per output point.
    pub out_features: usize,
    /// Batch-norm epsilon (PointPillars uses 1e-3).
    #[config(default = 1e-3)]
    pub epsilon: f64,
    /// Batch-norm momentum (PointPillars uses 0.01).
    #[config(default = 0.01)]
    pub momentum: f64,
}

impl PfnLayerConfig {
    /// Builds the layer on `device`.
    pub fn init(&self, device: &Device) -> PfnLayer {
        PfnLayer {
            // No bias: the batch norm that follows removes it anyway.
            linear: LinearConfig::new(self.in_features, self.out_features)
                .with_bias(false)
                .init(device),
            norm: BatchNormConfig::new(self.out_features)
                .with_epsilon(self.epsilon)
                .with_momentum(self.momentum)
                .init(device),
            activation: Relu::new(),
        }
    }
}

/// A point-wise PFN layer: `y = ReLU(BN(W x))`, batch norm over the channel axis.
///
/// Shapes: `points: [B, P, N, D_in]`, `mask: [B, P, N]` (1 = real point) →
/// `[B, P, N, D_out]`. Padded points are zeroed *before* the linear map, so the batch-norm
/// statistics never depend on what the padding holds (they do see the zeros; PointPillars does
/// the same).
///
/// The batch norm and the ReLU run as one fused op on Flex
/// ([`stalefusion_kernels::norm_act`]), on the linear map's `[B·P·N, D_out]` output as it is:
/// the channel is its contiguous axis, which the op's rows layout reads without a transpose.
#[derive(Module, Debug)]
pub struct PfnLayer {
    pub(crate) linear: Linear,
    pub(crate) norm: BatchNorm,
    /// Always ReLU, applied with `norm` by the fused op; kept as a field so the module's
    /// record (and so saved models) is unchanged.
    activation: Relu,
}

impl PfnLayer {
    /// Applies the layer to every point; see [`PfnLayer`] for shapes.
    pub fn forward(&self, points: Tensor<4>, mask: Tensor<3>) -> Tensor<4> {
        let [b, p, n, d] = points.dims();
        let x = points * mask.unsqueeze_dim::<4>(3);
        let x = self.linear.forward(x.reshape([b * p * n, d]));
        let x = batch_norm_act(&self.norm, x, Activation::Relu);
        let [_, c] = x.dims();
        x.reshape([b, p, n, c])
    }

    /// Applies the layer to rows of real points `[R, D_in]` → `[R, D_out]`: the batch-norm
    /// statistics are those of these rows alone.
    pub fn forward_rows(&self, rows: Tensor<2>) -> Tensor<2> {
        batch_norm_act(&self.norm, self.linear.forward(rows), Activation::Relu)
    }

    /// Features per output point.
    pub fn out_features(&self) -> usize {
        self.linear.weight.dims()[1]
    }
}

/// Max over the points of each pillar, ignoring padded points:
/// `out[b, p, c] = max_{n : mask[b,p,n] = 1} x[b, p, n, c]`, and exactly `0` for a pillar with
/// no real point.
///
/// Shapes: `x: [B, P, N, C]`, `mask: [B, P, N]` (1 = real point) → `[B, P, C]`.
///
/// On plain Flex `f32` tensors (inference) it is one pass over the pillars, in parallel; under
/// autodiff and on other backends it is composed from Burn ops (mask, max, mask).
pub fn masked_max(x: Tensor<4>, mask: Tensor<3>) -> Tensor<3> {
    match masked_max_flex(&x, &mask) {
        Some(out) => out,
        None => masked_max_composed(x, mask),
    }
}

/// [`masked_max`] from Burn ops: padded points set far below any real one, the max over the
/// points, empty pillars set to 0.
fn masked_max_composed(x: Tensor<4>, mask: Tensor<3>) -> Tensor<3> {
    let [b, p, n, c] = x.dims();
    let padded = mask.clone().lower_equal_elem(0.5).unsqueeze_dim::<4>(3);
    let pooled = x
        .mask_fill(padded.expand([b, p, n, c]), PAD_VALUE)
        .max_dim(2);
    let empty = mask.max_dim(2).lower_equal_elem(0.5).unsqueeze_dim::<4>(3);
    pooled
        .mask_fill(empty.expand([b, p, 1, c]), 0.0)
        .reshape([b, p, c])
}

/// Pillars per rayon task of [`masked_max_flex`].
const PILLARS_PER_TASK: usize = 256;

/// [`masked_max`] on plain Flex `f32` tensors, or `None` for the composed path. Flex reduces
/// the point axis of `[B, P, N, C]` with a strided loop on one thread; this reads each
/// pillar's `N × C` block once, pillars in parallel. Only a real point can win (so no padding
/// value is needed), and a pillar without one gives 0, as in the composed path.
fn masked_max_flex(x: &Tensor<4>, mask: &Tensor<3>) -> Option<Tensor<3>> {
    if x.dtype() != DType::F32 || mask.dtype() != DType::F32 {
        return None;
    }
    let (xf, mf) = (as_flex(x)?.to_contiguous(), as_flex(mask)?.to_contiguous());
    let (xs, ms) = (xf.as_slice::<f32>()?, mf.as_slice::<f32>()?);
    let [b, p, n, c] = x.dims();
    let mut out = vec![0.0f32; b * p * c];
    if !out.is_empty() && n > 0 {
        out.par_chunks_mut(PILLARS_PER_TASK * c)
            .zip(xs.par_chunks(PILLARS_PER_TASK * n * c))
            .zip(ms.par_chunks(PILLARS_PER_TASK * n))
            .for_each(|((out, x), mask)| {
                for ((out, x), mask) in out
                    .chunks_exact_mut(c)
                    .zip(x.chunks_exact(n * c))
                    .zip(mask.chunks_exact(n))
                {
                    let mut real = x.chunks_exact(c).zip(mask).filter(|(_, m)| **m > 0.5);
                    let Some((first, _)) = real.next() else {
                        continue;
                    };
                    out.copy_from_slice(first);
                    for (point, _) in real {
                        for (o, &v) in out.iter_mut().zip(point) {
                            if v > *o {
                                *o = v;
                            }
                        }
                    }
                }
            });
    }
    let out = FlexTensor::from_data(TensorData::new(out, [b, p, c]));
    Some(Tensor::from_primitive::<Flex>(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::uniform;

    const SHAPE: [usize; 4] = [2, 6, 9, 5];
    const OUT: usize = 12;

    use stalefusion_testkit::assert_close;

    /// The one-pass inference path against the composed ops: the same values exactly, with
    /// empty pillars, single-point pillars and all-negative features among them.
    #[test]
    fn masked_max_on_flex_matches_the_composed_ops() {
        let device = Device::flex();
        let [b, p, n, c] = [2, 700, 7, 5];
        let x = uniform([b, p, n, c], -3.0, 1.0, 7, &device);
        // Pillar k holds its first k % (n + 1) points: 0 (empty) up to all n.
        let mask: Vec<f32> = (0..b * p)
            .flat_map(|k| (0..n).map(move |i| f32::from(u8::from(i < k % (n + 1)))))
            .collect();
        let mask = Tensor::<3>::from_data(TensorData::new(mask, [b, p, n]), &device);
        let fused = masked_max(x.clone(), mask.clone());
        assert!(
            masked_max_flex(&x, &mask).is_some(),
            "plain Flex takes the one-pass path"
        );
        let composed = masked_max_composed(x, mask);
        let (fused, composed): (Vec<f32>, Vec<f32>) = (
            fused.into_data().try_into_vec().unwrap(),
            composed.into_data().try_into_vec().unwrap(),
        );
        assert_eq!(fused, composed);
        assert!(fused.iter().any(|&v| v < 0.0) && fused.contains(&0.0));
    }

    /// The layer as it was before the fused op: Burn's batch norm, then its ReLU.
    fn composed(
        layer: &PfnLayer,
        norm: &BatchNorm,
        points: Tensor<4>,
        mask: Tensor<3>,
    ) -> Tensor<4> {
        let [b, p, n, d] = points.dims();
        let x = points * mask.unsqueeze_dim::<4>(3);
        let x = layer.linear.forward(x.reshape([b * p * n, d]));
        let x = layer.activation.forward(norm.forward(x));
        let [_, c] = x.dims();
        x.reshape([b, p, n, c])
    }

    /// Training forward (output, gradients, running statistics), then inference with the
    /// updated statistics, against the composed ops.
    #[test]
    fn fused_norm_relu_matches_the_composed_layer() {
        let device = Device::flex().autodiff();
        let cfg = PfnLayerConfig::new(SHAPE[3], OUT);
        let layer = cfg.init(&device);
        // A fresh batch norm is in the same state as the layer's (γ = 1, β = 0, default
        // running statistics), with its own running state.
        let norm = cfg.init(&device).norm;
        let [b, p, n, _] = SHAPE;
        let points = uniform(SHAPE, -1.0, 2.0, 1, &device);
        let mask = uniform([b, p, n], 0.0, 1.0, 2, &device)
            .greater_elem(0.3)
            .float();
        let w = uniform([b, p, n, OUT], -1.0, 1.0, 3, &device);

        // The layer's `[B·P·N, D_out]` batch norm input takes the fused op (rows layout).
        let probe = uniform([b * p * n, OUT], -1.0, 1.0, 9, &device).require_grad();
        assert!(
            stalefusion_kernels::norm_act::try_batch_norm_act_fused(
                &cfg.init(&device).norm,
                probe,
                Activation::Relu
            )
            .is_ok()
        );

        let fused = layer.forward(points.clone(), mask.clone());
        let reference = composed(&layer, &norm, points.clone(), mask.clone());
        assert_close("train forward", fused.to_data(), reference.to_data(), 1e-5);
        let fused_grads = (fused * w.clone()).sum().backward();
        let reference_grads = (reference * w).sum().backward();
        let weight = layer.linear.weight.val();
        let weight_grad = |g| weight.grad(g).expect("a weight gradient").into_data();
        assert_close(
            "weight",
            weight_grad(&fused_grads),
            weight_grad(&reference_grads),
            1e-4,
        );
        for (what, f, r) in [
            ("gamma", &layer.norm.gamma, &norm.gamma),
            ("beta", &layer.norm.beta, &norm.beta),
        ] {
            assert_close(
                what,
                f.val().grad(&fused_grads).unwrap().into_data(),
                r.val().grad(&reference_grads).unwrap().into_data(),
                1e-4,
            );
        }
        let stats = |n: &BatchNorm| {
            [
                n.running_mean.value_sync().into_data(),
                n.running_var.value_sync().into_data(),
            ]
        };
        for (f, r) in stats(&layer.norm).into_iter().zip(stats(&norm)) {
            assert_close("running statistics", f, r, 1e-5);
        }

        let (layer, norm) = (layer.valid(), norm.valid());
        let inner = Device::flex();
        let points = uniform(SHAPE, -1.0, 2.0, 4, &inner);
        let mask = Tensor::from_data(mask.to_data(), &inner);
        let fused = layer.forward(points.clone(), mask.clone());
        let reference = composed(&layer, &norm, points, mask);
        assert_close("inference", fused.into_data(), reference.into_data(), 1e-5);
    }
}
