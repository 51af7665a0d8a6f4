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
/// A stride-1 "same" max pool pads with −∞, so a pool of size `k + (k₀ − 1)` equals the
/// pool of size `k₀` applied to the pool of size `k` (the window of the cascade is the union
/// of the windows it covers, clipped to the image the same way): `maxpool_9 =
/// maxpool_5 ∘ maxpool_5`, `maxpool_13 = maxpool_5 ∘ maxpool_9` (YOLOv5's SPPF). The forward
/// takes that cascade wherever the sizes allow it, the same values at 75 instead of 275
/// comparisons per output for 5, 9, 13.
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
        for (i, pool) in self.pools.iter().enumerate() {
            let branch = if self.cascades(i) {
                self.pools[0].forward(branches[i].clone())
            } else {
                pool.forward(h.clone())
            };
            branches.push(branch);
        }
        self.conv2.forward(Tensor::cat(branches, 1))
    }

    /// Whether pool `i` equals the first pool applied to pool `i − 1`'s output: square
    /// kernels with `k_i = k_{i−1} + k_0 − 1`.
    fn cascades(&self, i: usize) -> bool {
        let [k0, k0w] = self.pools[0].kernel_size;
        i > 0 && k0 == k0w && {
            let k = self.pools[i - 1].kernel_size[0];
            self.pools[i].kernel_size == [k + k0 - 1; 2]
        }
    }

    /// The block without the cascade: every pool applied to `conv1(x)` (the reference of
    /// the tests).
    #[cfg(test)]
    fn forward_direct(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.conv1.forward(x);
        let mut branches = vec![h.clone()];
        branches.extend(self.pools.iter().map(|pool| pool.forward(h.clone())));
        self.conv2.forward(Tensor::cat(branches, 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_testkit::{assert_close, uniform};

    /// The cascade gives the values and gradients of the direct pools, on a map small
    /// enough that the large windows reach past every border, and with a kernel list that
    /// is not a cascade.
    #[test]
    fn the_pool_cascade_equals_the_direct_pools() {
        let device = Device::flex().autodiff();
        for kernels in [vec![5, 9, 13], vec![3, 5, 7], vec![5, 7, 13]] {
            device.seed(3);
            let block = SppBottleneckConfig::new(6, 5)
                .with_kernel_sizes(kernels.clone())
                .init(&device);
            for shape in [[2, 6, 6, 11], [1, 6, 3, 4]] {
                let x = uniform(shape, -2.0, 2.0, 11, &device).require_grad();
                let w = uniform([shape[0], 5, shape[2], shape[3]], -1.0, 1.0, 12, &device);
                let run = |cascade: bool| {
                    let y = if cascade {
                        block.forward(x.clone())
                    } else {
                        block.forward_direct(x.clone())
                    };
                    let grads = (y.clone() * w.clone()).sum().backward();
                    (
                        y.into_data(),
                        x.grad(&grads).expect("input grad").into_data(),
                    )
                };
                let (a, b) = (run(true), run(false));
                let what = format!("{kernels:?} {shape:?}");
                assert_close(&format!("forward {what}"), a.0, b.0, 1e-6);
                assert_close(&format!("input grad {what}"), a.1, b.1, 1e-5);
            }
        }
    }
}
