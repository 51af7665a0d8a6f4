//! PAFPN: YOLOX's path-aggregation neck over dark3, dark4 and dark5.

use burn::prelude::*;

use crate::blocks::{BaseConv, BaseConvConfig, SpatialConv, SpatialConvConfig};
use crate::bottleneck::{CspLayer, CspLayerConfig};
use crate::config::YoloxConfig;
use crate::darknet::DarknetFeatures;
use stalefusion_kernels::resample::upsample_nearest_2x;

/// The backbone's multi-scale image features.
#[derive(Debug, Clone)]
pub struct YoloxFeatures {
    /// Stride 8, `[B, ⌊256·w⌋, H/8, W/8]`.
    pub s8: Tensor<4>,
    /// Stride 16, `[B, ⌊512·w⌋, H/16, W/16]`.
    pub s16: Tensor<4>,
    /// Stride 32, `[B, ⌊1024·w⌋, H/32, W/32]`.
    pub s32: Tensor<4>,
}

/// Path-aggregation FPN (Liu et al. 2018, as in YOLOX), with `[c3, c4, c5] = ⌊[256, 512,
/// 1024]·w⌋` and `↑` nearest 2x upsampling:
///
/// ```text
/// top-down:  t5 = lateral(dark5)                      c5 → c4, s32
///            m4 = CSP([↑t5, dark4])                   2·c4 → c4, s16
///            t4 = reduce(m4)                          c4 → c3, s16
///            s8 = CSP([↑t4, dark3])                   2·c3 → c3, s8
/// bottom-up: s16 = CSP([down(s8), t4])                2·c3 → c4, s16
///            s32 = CSP([down(s16), t5])               2·c4 → c5, s32
/// ```
#[derive(Module, Debug)]
pub struct Pafpn {
    lateral5: BaseConv,
    csp_p4: CspLayer,
    reduce4: BaseConv,
    csp_p3: CspLayer,
    down3: SpatialConv,
    csp_n3: CspLayer,
    down4: SpatialConv,
    csp_n4: CspLayer,
}

impl Pafpn {
    /// Builds the neck of `config`.
    ///
    /// # Panics
    /// If the configuration is invalid ([`YoloxConfig::validate`]).
    pub fn new(config: &YoloxConfig, device: &Device) -> Self {
        let ch = config.channels().unwrap_or_else(|err| panic!("{err}"));
        let [c3, c4, c5] = ch.out;
        let (n, dw) = (ch.pafpn_depth, config.depthwise);
        let csp = |cin: usize, cout: usize| {
            CspLayerConfig::new(cin, cout, n)
                .with_shortcut(false)
                .with_depthwise(dw)
                .init(device)
        };
        let down = |c: usize| {
            SpatialConvConfig::new(c, c, 3)
                .with_stride(2)
                .with_depthwise(dw)
                .init(device)
        };
        Self {
            lateral5: BaseConvConfig::new(c5, c4, 1).init(device),
            csp_p4: csp(2 * c4, c4),
            reduce4: BaseConvConfig::new(c4, c3, 1).init(device),
            csp_p3: csp(2 * c3, c3),
            down3: down(c3),
            csp_n3: csp(2 * c3, c4),
            down4: down(c4),
            csp_n4: csp(2 * c4, c5),
        }
    }

    /// Runs the neck; see [`Pafpn`].
    pub fn forward(&self, features: DarknetFeatures) -> YoloxFeatures {
        let DarknetFeatures {
            dark3,
            dark4,
            dark5,
        } = features;
        let t5 = self.lateral5.forward(dark5);
        let m4 = self
            .csp_p4
            .forward(Tensor::cat(vec![upsample_nearest_2x(t5.clone()), dark4], 1));
        let t4 = self.reduce4.forward(m4);
        let s8 = self
            .csp_p3
            .forward(Tensor::cat(vec![upsample_nearest_2x(t4.clone()), dark3], 1));
        let s16 = self
            .csp_n3
            .forward(Tensor::cat(vec![self.down3.forward(s8.clone()), t4], 1));
        let s32 = self
            .csp_n4
            .forward(Tensor::cat(vec![self.down4.forward(s16.clone()), t5], 1));
        YoloxFeatures { s8, s16, s32 }
    }
}
