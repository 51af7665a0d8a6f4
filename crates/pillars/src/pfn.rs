//! One Pillar Feature Net layer and the masked max over the points of a pillar.

use burn::nn::{BatchNorm, BatchNormConfig, Linear, LinearConfig, Relu};
use burn::prelude::*;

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
#[derive(Module, Debug)]
pub struct PfnLayer {
    linear: Linear,
    norm: BatchNorm,
    activation: Relu,
}

impl PfnLayer {
    /// Applies the layer to every point; see [`PfnLayer`] for shapes.
    pub fn forward(&self, points: Tensor<4>, mask: Tensor<3>) -> Tensor<4> {
        let [b, p, n, d] = points.dims();
        let x = points * mask.unsqueeze_dim::<4>(3);
        let x = self.linear.forward(x.reshape([b * p * n, d]));
        let x = self.activation.forward(self.norm.forward(x));
        let [_, c] = x.dims();
        x.reshape([b, p, n, c])
    }
}

/// Max over the points of each pillar, ignoring padded points:
/// `out[b, p, c] = max_{n : mask[b,p,n] = 1} x[b, p, n, c]`, and exactly `0` for a pillar with
/// no real point.
///
/// Shapes: `x: [B, P, N, C]`, `mask: [B, P, N]` (1 = real point) → `[B, P, C]`.
pub fn masked_max(x: Tensor<4>, mask: Tensor<3>) -> Tensor<3> {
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
