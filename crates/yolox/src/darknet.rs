//! CSPDarknet: the Focus stem and the four CSP stages dark2 … dark5.

use burn::prelude::*;

use crate::blocks::{BaseConv, BaseConvConfig, SpatialConv, SpatialConvConfig};
use crate::bottleneck::{CspLayer, CspLayerConfig, SppBottleneck, SppBottleneckConfig};
use crate::config::YoloxConfig;

/// Focus stem: space-to-depth then a 3x3 [`BaseConv`].
///
/// `z[b, (2·dx + dy)·C + c, i, j] = x[b, c, 2i + dy, 2j + dx]` (the YOLOX order: top-left,
/// bottom-left, top-right, bottom-right), `y = BaseConv_3x3(z)`.
/// Shapes: `[B, C, H, W] → [B, C_out, H/2, W/2]` (`H`, `W` even).
#[derive(Module, Debug)]
pub struct Focus {
    conv: BaseConv,
}

impl Focus {
    fn new(in_channels: usize, out_channels: usize, device: &Device) -> Self {
        Self {
            conv: BaseConvConfig::new(4 * in_channels, out_channels, 3).init(device),
        }
    }

    /// Applies the stem; see [`Focus`].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.conv.forward(space_to_depth(x))
    }
}

/// `z[b, (2·dx + dy)·C + c, i, j] = x[b, c, 2i + dy, 2j + dx]`: `[B, C, H, W] → [B, 4C, H/2, W/2]`.
fn space_to_depth(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h / 2, 2, w / 2, 2])
        .permute([0, 5, 3, 1, 2, 4])
        .reshape([b, 4 * c, h / 2, w / 2])
}

/// A downsampling stage: a stride-2 3x3 conv, an optional SPP (dark5) and a CSP layer.
#[derive(Module, Debug)]
pub struct DarkStage {
    down: SpatialConv,
    spp: Option<SppBottleneck>,
    csp: CspLayer,
}

impl DarkStage {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = self.down.forward(x);
        let x = match &self.spp {
            Some(spp) => spp.forward(x),
            None => x,
        };
        self.csp.forward(x)
    }
}

/// The CSPDarknet outputs the PAFPN consumes.
#[derive(Debug, Clone)]
pub struct DarknetFeatures {
    /// Stride 8, `[B, 4·base, H/8, W/8]`.
    pub dark3: Tensor<4>,
    /// Stride 16, `[B, 8·base, H/16, W/16]`.
    pub dark4: Tensor<4>,
    /// Stride 32, `[B, 16·base, H/32, W/32]`.
    pub dark5: Tensor<4>,
}

/// CSPDarknet (YOLOv5/YOLOX): `stem → dark2 → dark3 → dark4 → dark5`.
///
/// With `base = ⌊64·width⌋` and `n = max(round(3·depth), 1)`: stem = Focus(3 → base);
/// dark2 = conv(base → 2·base, s2) + CSP(n); dark3 = conv(→ 4·base, s2) + CSP(3n);
/// dark4 = conv(→ 8·base, s2) + CSP(3n); dark5 = conv(→ 16·base, s2) + SPP + CSP(n, no
/// shortcut). Input `[B, 3, H, W]` with `H`, `W` multiples of 32.
#[derive(Module, Debug)]
pub struct CspDarknet {
    stem: Focus,
    dark2: DarkStage,
    dark3: DarkStage,
    dark4: DarkStage,
    dark5: DarkStage,
}

impl CspDarknet {
    /// Builds the darknet of `config`.
    ///
    /// # Panics
    /// If the configuration is invalid ([`YoloxConfig::validate`]).
    pub fn new(config: &YoloxConfig, device: &Device) -> Self {
        let ch = config.channels().unwrap_or_else(|err| panic!("{err}"));
        let (base, n, dw) = (ch.base, ch.base_depth, config.depthwise);
        let stage = |cin: usize, cout: usize, depth: usize, spp: bool| DarkStage {
            down: SpatialConvConfig::new(cin, cout, 3)
                .with_stride(2)
                .with_depthwise(dw)
                .init(device),
            spp: spp.then(|| SppBottleneckConfig::new(cout, cout).init(device)),
            csp: CspLayerConfig::new(cout, cout, depth)
                .with_shortcut(!spp)
                .with_depthwise(dw)
                .init(device),
        };
        Self {
            stem: Focus::new(config.in_channels, base, device),
            dark2: stage(base, 2 * base, n, false),
            dark3: stage(2 * base, 4 * base, 3 * n, false),
            dark4: stage(4 * base, 8 * base, 3 * n, false),
            dark5: stage(8 * base, 16 * base, n, true),
        }
    }

    /// Runs the darknet; see [`CspDarknet`].
    pub fn forward(&self, image: Tensor<4>) -> DarknetFeatures {
        let x = self.stem.forward(image);
        let x = self.dark2.forward(x);
        let dark3 = self.dark3.forward(x);
        let dark4 = self.dark4.forward(dark3.clone());
        let dark5 = self.dark5.forward(dark4.clone());
        DarknetFeatures {
            dark3,
            dark4,
            dark5,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn space_to_depth_follows_the_yolox_order() {
        let device = Device::flex();
        let (b, c, h, w) = (2, 3, 4, 6);
        let values: Vec<f32> = (0..b * c * h * w).map(|v| v as f32).collect();
        let x = Tensor::<4>::from_data(TensorData::new(values.clone(), [b, c, h, w]), &device);
        let z: Vec<f32> = space_to_depth(x).into_data().try_into_vec().unwrap();
        let (h2, w2) = (h / 2, w / 2);
        for (bi, ci, i, j, dy, dx) in (0..b).flat_map(|bi| {
            (0..c).flat_map(move |ci| {
                (0..h2).flat_map(move |i| {
                    (0..w2).flat_map(move |j| {
                        (0..2).flat_map(move |dy| (0..2).map(move |dx| (bi, ci, i, j, dy, dx)))
                    })
                })
            })
        }) {
            let zc = (2 * dx + dy) * c + ci;
            let got = z[((bi * 4 * c + zc) * h2 + i) * w2 + j];
            let want = values[((bi * c + ci) * h + 2 * i + dy) * w + 2 * j + dx];
            assert_eq!(got, want, "b{bi} c{ci} i{i} j{j} dy{dy} dx{dx}");
        }
    }
}
