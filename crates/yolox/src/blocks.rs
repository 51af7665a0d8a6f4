//! Convolution blocks: `BaseConv` (conv + BN + SiLU) and its optional depthwise-separable form.

use burn::nn::activation::SiLU;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::prelude::*;

/// Configuration of a [`BaseConv`].
#[derive(Config, Debug)]
pub struct BaseConvConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel size (odd).
    pub kernel_size: usize,
    /// Stride.
    #[config(default = 1)]
    pub stride: usize,
    /// Convolution groups (`in_channels` for a depthwise convolution).
    #[config(default = 1)]
    pub groups: usize,
    /// Batch-norm epsilon (YOLOX: 1e-3).
    #[config(default = 1e-3)]
    pub epsilon: f64,
    /// Batch-norm momentum (YOLOX: 0.03).
    #[config(default = 0.03)]
    pub momentum: f64,
}

impl BaseConvConfig {
    /// Builds the block on `device`.
    pub fn init(&self, device: &Device) -> BaseConv {
        let pad = (self.kernel_size - 1) / 2;
        BaseConv {
            // No bias: the batch norm that follows removes it.
            conv: Conv2dConfig::new(
                [self.in_channels, self.out_channels],
                [self.kernel_size, self.kernel_size],
            )
            .with_stride([self.stride, self.stride])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .with_groups(self.groups)
            .with_bias(false)
            .init(device),
            norm: BatchNormConfig::new(self.out_channels)
                .with_epsilon(self.epsilon)
                .with_momentum(self.momentum)
                .init(device),
            activation: SiLU::new(),
        }
    }
}

/// YOLOX `BaseConv`: `y = SiLU(BN(conv_k,s(x)))`, padding `(k - 1) / 2`.
///
/// Shapes: `[B, C_in, H, W] → [B, C_out, ⌈H/s⌉, ⌈W/s⌉]`.
#[derive(Module, Debug)]
pub struct BaseConv {
    conv: Conv2d,
    norm: BatchNorm,
    activation: SiLU,
}

impl BaseConv {
    /// Applies the block; see [`BaseConv`].
    ///
    /// The batch norm and the SiLU run as one fused op on Flex ([`crate::fused`]; same values,
    /// gradients and running-statistic updates as `activation.forward(norm.forward(·))`, which
    /// runs on every other backend). `activation` is always [`SiLU`], which has no state.
    /// Under autodiff on Flex the convolution is one node with a hand-written backward
    /// ([`stalefusion_kernels::conv`]; same values and gradients as `conv.forward(·)`).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = stalefusion_kernels::conv::conv2d(&self.conv, x);
        crate::fused::batch_norm_silu(&self.norm, y)
    }
}

/// Configuration of a [`SpatialConv`].
#[derive(Config, Debug)]
pub struct SpatialConvConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel size (odd).
    pub kernel_size: usize,
    /// Stride.
    #[config(default = 1)]
    pub stride: usize,
    /// Depthwise-separable (YOLOX `DWConv`) instead of a dense [`BaseConv`].
    #[config(default = false)]
    pub depthwise: bool,
}

impl SpatialConvConfig {
    /// Builds the block on `device`.
    pub fn init(&self, device: &Device) -> SpatialConv {
        if self.depthwise {
            SpatialConv {
                depthwise: Some(
                    BaseConvConfig::new(self.in_channels, self.in_channels, self.kernel_size)
                        .with_stride(self.stride)
                        .with_groups(self.in_channels)
                        .init(device),
                ),
                conv: BaseConvConfig::new(self.in_channels, self.out_channels, 1).init(device),
            }
        } else {
            SpatialConv {
                depthwise: None,
                conv: BaseConvConfig::new(self.in_channels, self.out_channels, self.kernel_size)
                    .with_stride(self.stride)
                    .init(device),
            }
        }
    }
}

/// A `k x k` convolution block: a dense [`BaseConv`], or YOLOX's `DWConv` (a depthwise
/// `BaseConv` with `groups = C_in` followed by a pointwise 1x1 `BaseConv`) when depthwise.
///
/// Shapes: `[B, C_in, H, W] → [B, C_out, ⌈H/s⌉, ⌈W/s⌉]`.
#[derive(Module, Debug)]
pub struct SpatialConv {
    depthwise: Option<BaseConv>,
    conv: BaseConv,
}

impl SpatialConv {
    /// Applies the block; see [`SpatialConv`].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = match &self.depthwise {
            Some(depthwise) => depthwise.forward(x),
            None => x,
        };
        self.conv.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depthwise_block_has_fewer_parameters_and_same_shape() {
        let device = Device::flex();
        let dense = SpatialConvConfig::new(16, 32, 3)
            .with_stride(2)
            .init(&device);
        let dw = SpatialConvConfig::new(16, 32, 3)
            .with_stride(2)
            .with_depthwise(true)
            .init(&device);
        let x = Tensor::<4>::ones([1, 16, 8, 8], &device);
        assert_eq!(dense.forward(x.clone()).dims(), [1, 32, 4, 4]);
        assert_eq!(dw.forward(x).dims(), [1, 32, 4, 4]);
        assert!(crate::trainable_params(&dw) < crate::trainable_params(&dense));
    }
}
