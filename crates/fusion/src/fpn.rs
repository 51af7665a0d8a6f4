//! The feature pyramid after fusion: strides 8, 16 and 32 with a common channel count.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::prelude::*;
use stalefusion_kernels::conv::conv2d;
use stalefusion_kernels::resample::upsample_nearest_2x;

use crate::error::{FusionConfigError, check_channels};

/// Configuration of a [`FusionFpn`].
#[derive(Config, Debug)]
pub struct FusionFpnConfig {
    /// Input channels at strides 8 (the fused map), 16 and 32 (the image backbone's maps).
    pub in_channels: [usize; 3],
    /// Output channels of every level.
    pub out_channels: usize,
}

impl FusionFpnConfig {
    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), FusionConfigError> {
        check_channels(&[
            ("in_channels[0]", self.in_channels[0]),
            ("in_channels[1]", self.in_channels[1]),
            ("in_channels[2]", self.in_channels[2]),
            ("out_channels", self.out_channels),
        ])
    }

    /// Builds the FPN on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self, device: &Device) -> FusionFpn {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        let c = self.out_channels;
        let lateral = |cin: usize| Conv2dConfig::new([cin, c], [1, 1]).init(device);
        let output = || {
            Conv2dConfig::new([c, c], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        FusionFpn {
            lateral: self.in_channels.map(lateral).into(),
            output: vec![output(), output(), output()],
        }
    }
}

/// Feature pyramid network (Lin et al. 2017), top-down with nearest 2x upsampling `↑`:
///
/// `t32 = l32(x32)`, `t16 = l16(x16) + ↑t32`, `t8 = l8(x8) + ↑t16`, `p_s = conv_3x3(t_s)`,
/// with 1x1 lateral convolutions `l_s`.
///
/// Shapes: `x8: [B, C_8, h, w]`, `x16: [B, C_16, h/2, w/2]`, `x32: [B, C_32, h/4, w/4]` →
/// `p8, p16, p32` with `C_O` channels at the same sizes.
#[derive(Module, Debug)]
pub struct FusionFpn {
    lateral: Vec<Conv2d>,
    output: Vec<Conv2d>,
}

impl FusionFpn {
    /// Runs the pyramid; returns `[p8, p16, p32]`. See [`FusionFpn`].
    ///
    /// # Panics
    /// If the levels are not successive factors of 2 apart.
    pub fn forward(&self, x8: Tensor<4>, x16: Tensor<4>, x32: Tensor<4>) -> [Tensor<4>; 3] {
        let [_, _, h, w] = x8.dims();
        let [_, _, h16, w16] = x16.dims();
        let [_, _, h32, w32] = x32.dims();
        assert!(
            (h, w) == (2 * h16, 2 * w16) && (h16, w16) == (2 * h32, 2 * w32),
            "fusion fpn: level sizes {h}x{w}, {h16}x{w16}, {h32}x{w32} are not strides 8/16/32"
        );
        let t32 = conv2d(&self.lateral[2], x32);
        let t16 = conv2d(&self.lateral[1], x16) + upsample_nearest_2x(t32.clone());
        let t8 = conv2d(&self.lateral[0], x8) + upsample_nearest_2x(t16.clone());
        [
            conv2d(&self.output[0], t8),
            conv2d(&self.output[1], t16),
            conv2d(&self.output[2], t32),
        ]
    }
}
