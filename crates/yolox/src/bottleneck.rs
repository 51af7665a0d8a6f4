//! YOLOX bottlenecks: the residual `Bottleneck`, the `CSPLayer` built from them and the SPP
//! bottleneck of dark5.

use burn::nn::PaddingConfig2d;
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::prelude::*;

use crate::blocks::{BaseConv, BaseConvConfig, SpatialConv, SpatialConvConfig};

/// Configuration of a [`Bottleneck`].
#[derive(Config, Debug)]
pub struct BottleneckConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Add the input to the output (only when `in_channels == out_channels`).
    #[config(default = true)]
    pub shortcut: bool,
    /// Hidden width as a fraction of `out_channels`.
    #[config(default = 0.5)]
    pub expansion: f64,
    /// Depthwise-separable 3x3 convolution.
    #[config(default = false)]
    pub depthwise: bool,
}

impl BottleneckConfig {
    /// Builds the block on `device`.
    pub fn init(&self, device: &Device) -> Bottleneck {
        let hidden = (self.out_channels as f64 * self.expansion) as usize;
        Bottleneck {
            conv1: BaseConvConfig::new(self.in_channels, hidden, 1).init(device),
            conv2: SpatialConvConfig::new(hidden, self.out_channels, 3)
                .with_depthwise(self.depthwise)
                .init(device),
            shortcut: self.shortcut && self.in_channels == self.out_channels,
        }
    }
}

/// Residual bottleneck: `y = conv3x3(conv1x1(x)) (+ x)`.
///
/// Shapes: `[B, C_in, H, W] → [B, C_out, H, W]`.
#[derive(Module, Debug)]
pub struct Bottleneck {
    conv1: BaseConv,
    conv2: SpatialConv,
    shortcut: bool,
}

impl Bottleneck {
    /// Applies the block; see [`Bottleneck`].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv2.forward(self.conv1.forward(x.clone()));
        if self.shortcut { y + x } else { y }
    }
}

/// Configuration of a [`CspLayer`].
#[derive(Config, Debug)]
pub struct CspLayerConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Number of bottlenecks `n`.
    pub depth: usize,
    /// Residual bottlenecks.
    #[config(default = true)]
    pub shortcut: bool,
    /// Hidden width as a fraction of `out_channels`.
    #[config(default = 0.5)]
    pub expansion: f64,
    /// Depthwise-separable 3x3 convolutions in the bottlenecks.
    #[config(default = false)]
    pub depthwise: bool,
}

impl CspLayerConfig {
    /// Builds the layer on `device`.
    pub fn init(&self, device: &Device) -> CspLayer {
        let hidden = (self.out_channels as f64 * self.expansion) as usize;
        CspLayer {
            conv1: BaseConvConfig::new(self.in_channels, hidden, 1).init(device),
            conv2: BaseConvConfig::new(self.in_channels, hidden, 1).init(device),
            conv3: BaseConvConfig::new(2 * hidden, self.out_channels, 1).init(device),
            blocks: (0..self.depth)
                .map(|_| {
                    BottleneckConfig::new(hidden, hidden)
                        .with_shortcut(self.shortcut)
                        .with_expansion(1.0)
                        .with_depthwise(self.depthwise)
                        .init(device)
                })
                .collect(),
        }
    }
}

/// Cross-stage-partial layer (CSP, YOLOX `CSPLayer`):
/// `y = conv3([blocks(conv1(x)), conv2(x)])`, `blocks` = `n` bottlenecks of width `C_out/2`.
///
/// Shapes: `[B, C_in, H, W] → [B, C_out, H, W]`.
#[derive(Module, Debug)]
pub struct CspLayer {
    conv1: BaseConv,
    conv2: BaseConv,
    conv3: BaseConv,
    blocks: Vec<Bottleneck>,
}

impl CspLayer {
    /// Applies the layer; see [`CspLayer`].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let main = self
            .blocks
            .iter()
            .fold(self.conv1.forward(x.clone()), |y, block| block.forward(y));
        let side = self.conv2.forward(x);
        self.conv3.forward(Tensor::cat(vec![main, side], 1))
    }
}

/// Configuration of an [`SppBottleneck`].
#[derive(Config, Debug)]
pub struct SppBottleneckConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Max-pool kernel sizes (odd; stride 1, "same" padding).
    #[config(default = "vec![5, 9, 13]")]
    pub kernel_sizes: Vec<usize>,
}

impl SppBottleneckConfig {
    /// Builds the block on `device`.
    pub fn init(&self, device: &Device) -> SppBottleneck {
        let hidden = self.in_channels / 2;
        SppBottleneck {
            conv1: BaseConvConfig::new(self.in_channels, hidden, 1).init(device),
            pools: self
                .kernel_sizes
                .iter()
                .map(|&k| {
                    let pad = k / 2;
                    MaxPool2dConfig::new([k, k])
                        .with_strides([1, 1])
                        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                        .init()
                })
                .collect(),
            conv2: BaseConvConfig::new(
                hidden * (self.kernel_sizes.len() + 1),
                self.out_channels,
                1,
            )
            .init(device),
        }
    }
}

/// Spatial pyramid pooling bottleneck (YOLOv3-SPP, YOLOX `SPPBottleneck`):
/// `h = conv1(x)`, `y = conv2([h, maxpool_5(h), maxpool_9(h), maxpool_13(h)])`.
///
/// Shapes: `[B, C_in, H, W] → [B, C_out, H, W]`.
#[derive(Module, Debug)]
pub struct SppBottleneck {
    conv1: BaseConv,
    pools: Vec<MaxPool2d>,
    conv2: BaseConv,
}

impl SppBottleneck {
    /// Applies the block; see [`SppBottleneck`].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.conv1.forward(x);
        let mut branches = Vec::with_capacity(self.pools.len() + 1);
        branches.push(h.clone());
        branches.extend(self.pools.iter().map(|pool| pool.forward(h.clone())));
        self.conv2.forward(Tensor::cat(branches, 1))
    }
}
