//! BEVFusion's dynamic fusion module, applied to the three stride-8 maps.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d, Relu};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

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
#[derive(Module, Debug)]
pub struct DynamicFusion {
    reduce: Conv2d,
    norm: BatchNorm,
    activation: Relu,
    attention: Conv2d,
}

impl DynamicFusion {
    /// Fuses the three stride-8 maps; see [`DynamicFusion`].
    pub fn forward(&self, lidar: Tensor<4>, radar: Tensor<4>, camera: Tensor<4>) -> Tensor<4> {
        let x = Tensor::cat(vec![lidar, radar, camera], 1);
        let fused = self
            .activation
            .forward(self.norm.forward(self.reduce.forward(x)));
        let pooled = fused.clone().mean_dim(2).mean_dim(3);
        let weights = sigmoid(self.attention.forward(pooled));
        fused * weights
    }
}
