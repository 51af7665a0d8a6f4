//! BEVFusion's dynamic fusion module, applied to the three stride-8 maps.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d, Relu};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use stalefusion_kernels::conv::conv2d;
use stalefusion_kernels::norm_act::{Activation, batch_norm_act};

use crate::error::{FusionConfigError, check_channels};

/// Configuration of a [`DynamicFusion`].
#[derive(Config, Debug)]
pub struct DynamicFusionConfig {
    /// LiDAR pillar channels `C_L`.
    pub lidar_channels: usize,
    /// Radar pillar channels `C_R`.
    pub radar_channels: usize,
    /// Camera stride-8 channels `C_C`.
    pub camera_channels: usize,
    /// Fused channels `C_F`.
    pub out_channels: usize,
}

impl DynamicFusionConfig {
    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), FusionConfigError> {
        check_channels(&[
            ("lidar_channels", self.lidar_channels),
            ("radar_channels", self.radar_channels),
            ("camera_channels", self.camera_channels),
            ("out_channels", self.out_channels),
        ])
    }

    /// Builds the module on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self, device: &Device) -> DynamicFusion {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        let cin = self.lidar_channels + self.radar_channels + self.camera_channels;
        DynamicFusion {
            // No bias: the batch norm that follows removes it.
            reduce: Conv2dConfig::new([cin, self.out_channels], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .with_bias(false)
                .init(device),
            norm: BatchNormConfig::new(self.out_channels).init(device),
            activation: Relu::new(),
            attention: Conv2dConfig::new([self.out_channels, self.out_channels], [1, 1])
                .init(device),
        }
    }
}

/// Dynamic fusion (BEVFusion, Liang et al. 2022, eq. 1–2), with `[·]` channel concatenation:
///
/// `F = ReLU(BN(conv_3x3([L, R, C])))`, `a = σ(W · avgpool(F) + b)`, `y = a ⊙ F`
/// (the channel attention `a: [B, C_F, 1, 1]` broadcast over the map).
///
/// Shapes: `L: [B, C_L, h, w]`, `R: [B, C_R, h, w]`, `C: [B, C_C, h, w]` → `[B, C_F, h, w]`.
///
/// `ReLU(BN(·))` runs as one fused op on Flex ([`stalefusion_kernels::norm_act`]).
#[derive(Module, Debug)]
pub struct DynamicFusion {
    reduce: Conv2d,
    norm: BatchNorm,
    /// Always ReLU, applied with `norm` by the fused op; kept as a field so the module's
    /// record (and so saved models) is unchanged.
    activation: Relu,
    attention: Conv2d,
}

impl DynamicFusion {
    /// Fuses the three stride-8 maps; see [`DynamicFusion`].
    pub fn forward(&self, lidar: Tensor<4>, radar: Tensor<4>, camera: Tensor<4>) -> Tensor<4> {
        let x = Tensor::cat(vec![lidar, radar, camera], 1);
        let fused = batch_norm_act(&self.norm, conv2d(&self.reduce, x), Activation::Relu);
        let pooled = fused.clone().mean_dim(2).mean_dim(3);
        let weights = sigmoid(conv2d(&self.attention, pooled));
        fused * weights
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::uniform;

    const B: usize = 2;
    const H: usize = 6;
    const W: usize = 10;

    fn config() -> DynamicFusionConfig {
        DynamicFusionConfig::new(4, 3, 5, 8)
    }

    use stalefusion_testkit::assert_close;

    fn inputs(seed: u64, device: &Device) -> [Tensor<4>; 3] {
        [(4, 0), (3, 1), (5, 2)].map(|(c, i)| uniform([B, c, H, W], -1.0, 1.0, seed + i, device))
    }

    /// The module as it was before the fused op: Burn's batch norm, then its ReLU.
    fn composed(m: &DynamicFusion, norm: &BatchNorm, [l, r, c]: [Tensor<4>; 3]) -> Tensor<4> {
        let x = Tensor::cat(vec![l, r, c], 1);
        let fused = m.activation.forward(norm.forward(m.reduce.forward(x)));
        let pooled = fused.clone().mean_dim(2).mean_dim(3);
        fused * sigmoid(m.attention.forward(pooled))
    }

    /// Training forward (output, gradients, running statistics), then inference with the
    /// updated statistics, against the composed ops.
    #[test]
    fn fused_norm_relu_matches_the_composed_module() {
        let device = Device::flex().autodiff();
        let module = config().init(&device);
        // A fresh batch norm is in the same state as the module's (γ = 1, β = 0, default
        // running statistics), with its own running state.
        let norm = config().init(&device).norm;
        let x = inputs(1, &device);
        let w = uniform([B, 8, H, W], -1.0, 1.0, 5, &device);

        let [l, r, c] = x.clone();
        let fused = module.forward(l, r, c);
        let reference = composed(&module, &norm, x);
        assert_close("train forward", fused.to_data(), reference.to_data(), 1e-5);
        let fg = (fused * w.clone()).sum().backward();
        let rg = (reference * w).sum().backward();
        let grad = |t: Tensor<1>, g| t.grad(g).expect("a gradient").into_data();
        let weight = module.reduce.weight.val();
        assert_close(
            "conv weight",
            weight.grad(&fg).unwrap().into_data(),
            weight.grad(&rg).unwrap().into_data(),
            1e-4,
        );
        assert_close(
            "gamma",
            grad(module.norm.gamma.val(), &fg),
            grad(norm.gamma.val(), &rg),
            1e-4,
        );
        assert_close(
            "beta",
            grad(module.norm.beta.val(), &fg),
            grad(norm.beta.val(), &rg),
            1e-4,
        );
        assert_close(
            "running mean",
            module.norm.running_mean.value_sync().into_data(),
            norm.running_mean.value_sync().into_data(),
            1e-5,
        );
        assert_close(
            "running var",
            module.norm.running_var.value_sync().into_data(),
            norm.running_var.value_sync().into_data(),
            1e-5,
        );

        let (module, norm) = (module.valid(), norm.valid());
        let x = inputs(10, &Device::flex());
        let [l, r, c] = x.clone();
        let fused = module.forward(l, r, c);
        let reference = composed(&module, &norm, x);
        assert_close("inference", fused.into_data(), reference.into_data(), 1e-5);
    }
}
