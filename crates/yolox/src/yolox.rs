//! The YOLOX-PAFPN image backbone: CSPDarknet then PAFPN.

use burn::prelude::*;

use crate::config::YoloxConfig;
use crate::darknet::CspDarknet;
use crate::pafpn::{Pafpn, YoloxFeatures};

impl YoloxConfig {
    /// Builds the backbone on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self, device: &Device) -> Yolox {
        Yolox {
            darknet: CspDarknet::new(self, device),
            pafpn: Pafpn::new(self, device),
        }
    }
}

/// YOLOX-PAFPN backbone: `image [B, 3, H, W] → CSPDarknet → PAFPN →`
/// [`YoloxFeatures`] `{ s8, s16, s32 }` with `⌊[256, 512, 1024]·width⌋` channels.
/// `H` and `W` must be multiples of 32.
#[derive(Module, Debug)]
pub struct Yolox {
    darknet: CspDarknet,
    pafpn: Pafpn,
}

impl Yolox {
    /// Runs the backbone; see [`Yolox`].
    ///
    /// # Panics
    /// If `H` or `W` is not a multiple of 32.
    pub fn forward(&self, image: Tensor<4>) -> YoloxFeatures {
        let [_, _, h, w] = image.dims();
        assert!(
            h % 32 == 0 && w % 32 == 0,
            "yolox: image {h} x {w} is not a multiple of the stride 32"
        );
        self.pafpn.forward(self.darknet.forward(image))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::YoloxPreset;
    use crate::params::trainable_params;
    use crate::testing::{params_without_gradient, uniform};
    use std::time::Instant;

    const B: usize = 2;
    const H: usize = 64;
    const W: usize = 128;

    #[test]
    fn shapes_for_every_preset() {
        let device = Device::flex();
        for preset in YoloxPreset::ALL {
            let config = preset.config();
            let model = config.init(&device);
            let image = uniform([B, 3, H, W], 0.0, 1.0, 1, &device);
            let start = Instant::now();
            let out = model.forward(image);
            let [c3, c4, c5] = config.out_channels();
            assert_eq!(out.s8.dims(), [B, c3, H / 8, W / 8], "{preset:?}");
            assert_eq!(out.s16.dims(), [B, c4, H / 16, W / 16], "{preset:?}");
            assert_eq!(out.s32.dims(), [B, c5, H / 32, W / 32], "{preset:?}");
            let _ = out.s32.into_data();
            println!(
                "{preset:?}: {} trainable parameters, forward [{B}, 3, {H}, {W}] {:?}",
                trainable_params(&model),
                start.elapsed()
            );
        }
    }

    #[test]
    fn parameter_counts_are_stable() {
        let device = Device::flex();
        let counts: Vec<usize> = YoloxPreset::ALL
            .iter()
            .map(|p| trainable_params(&p.config().init(&device)))
            .collect();
        // Backbone + PAFPN without a head; YOLOX's published totals (0.91 M / 5.06 M / 9.0 M)
        // add its detection head on top of these.
        assert_eq!(counts, [807_392, 3_968_400, 7_047_360]);
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let device = Device::flex().autodiff();
        for preset in [YoloxPreset::Nano, YoloxPreset::Tiny] {
            let model = preset.config().init(&device);
            let image = uniform([B, 3, H, W], 0.0, 1.0, 2, &device);
            let out = model.forward(image);
            let loss = [(out.s8, 3), (out.s16, 4), (out.s32, 5)]
                .into_iter()
                .map(|(f, seed)| {
                    let weights = uniform(f.dims(), -1.0, 1.0, seed, &device);
                    (f * weights).sum()
                })
                .reduce(|a, b| a + b)
                .unwrap();
            let grads = loss.backward();
            let (seen, bad) = params_without_gradient(&model, &grads);
            assert!(seen > 0);
            assert!(bad.is_empty(), "{preset:?}: no gradient for {bad:?}");
        }
    }

    #[test]
    fn burnpack_round_trip_is_bit_exact() {
        use burn::store::{BurnpackStore, ModuleSnapshot};
        let train = Device::flex().autodiff();
        let device = Device::flex();
        let config = YoloxPreset::Nano.config();
        // One training forward moves the batch-norm running statistics off their defaults.
        let model = config.init(&train);
        let _ = model.forward(uniform([B, 3, H, W], 0.0, 1.0, 6, &train));
        let model = model.valid();

        let mut store = BurnpackStore::from_bytes(None);
        model.save_into(&mut store).expect("save");
        let bytes = store.get_bytes().expect("bytes");
        let mut loaded = config.init(&device);
        let result = loaded
            .load_from(&mut BurnpackStore::from_bytes(Some(bytes)))
            .expect("load");
        assert!(result.is_success() && result.missing.is_empty() && result.unused.is_empty());

        let image = uniform([1, 3, 32, 64], 0.0, 1.0, 7, &device);
        let a = model.forward(image.clone());
        let b = loaded.forward(image);
        assert_eq!(a.s8.into_data(), b.s8.into_data());
        assert_eq!(a.s16.into_data(), b.s16.into_data());
        assert_eq!(a.s32.into_data(), b.s32.into_data());
    }

    #[test]
    #[should_panic(expected = "multiple of the stride 32")]
    fn rejects_an_image_not_divisible_by_32() {
        let device = Device::flex();
        let model = YoloxPreset::Nano.config().init(&device);
        let _ = model.forward(Tensor::zeros([1, 3, 48, 64], &device));
    }
}
