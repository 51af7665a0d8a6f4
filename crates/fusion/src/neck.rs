//! The fusion neck: dynamic fusion of the stride-8 maps, then the FPN.

use burn::prelude::*;

use crate::dynamic::{DynamicFusion, DynamicFusionConfig};
use crate::error::FusionConfigError;
use crate::fpn::{FusionFpn, FusionFpnConfig};
use crate::inputs::FusionInputs;

/// Configuration of a [`FusionNeck`].
#[derive(Config, Debug)]
pub struct FusionNeckConfig {
    /// LiDAR pillar channels `C_L`.
    pub lidar_channels: usize,
    /// Radar pillar channels `C_R`.
    pub radar_channels: usize,
    /// Camera channels at strides 8, 16 and 32 (the image backbone's outputs).
    pub camera_channels: [usize; 3],
    /// Channels of the fused stride-8 map `C_F`.
    pub fused_channels: usize,
    /// Channels of every output level `C_O`.
    pub out_channels: usize,
}

impl FusionNeckConfig {
    fn fusion(&self) -> DynamicFusionConfig {
        DynamicFusionConfig::new(
            self.lidar_channels,
            self.radar_channels,
            self.camera_channels[0],
            self.fused_channels,
        )
    }

    fn fpn(&self) -> FusionFpnConfig {
        FusionFpnConfig::new(
            [
                self.fused_channels,
                self.camera_channels[1],
                self.camera_channels[2],
            ],
            self.out_channels,
        )
    }

    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), FusionConfigError> {
        self.fusion().validate()?;
        self.fpn().validate()
    }

    /// Builds the neck on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self, device: &Device) -> FusionNeck {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        FusionNeck {
            fusion: self.fusion().init(device),
            fpn: self.fpn().init(device),
        }
    }
}

/// The fused multi-scale features handed to the decoder.
#[derive(Debug, Clone)]
pub struct FusionFeatures {
    /// Stride 8, `[B, C_O, h, w]`.
    pub s8: Tensor<4>,
    /// Stride 16, `[B, C_O, h/2, w/2]`.
    pub s16: Tensor<4>,
    /// Stride 32, `[B, C_O, h/4, w/4]`.
    pub s32: Tensor<4>,
}

/// Fusion neck: `fused = DynamicFusion(lidar, radar, camera.s8)`, then
/// `FPN(fused, camera.s16, camera.s32)` → [`FusionFeatures`].
///
/// Modality dropout is applied to the inputs before this (see
/// [`FusionInputs::drop_per_sample`]). With the camera dropped, `s16` and `s32` are constant
/// maps (only the FPN biases remain), because the coarse levels come from the image backbone
/// alone; `s8` still carries the LiDAR and radar features.
#[derive(Module, Debug)]
pub struct FusionNeck {
    fusion: DynamicFusion,
    fpn: FusionFpn,
}

impl FusionNeck {
    /// Fuses the backbone outputs; see [`FusionNeck`].
    pub fn forward(&self, inputs: FusionInputs) -> FusionFeatures {
        let FusionInputs {
            lidar,
            radar,
            camera,
        } = inputs;
        let fused = self.fusion.forward(lidar, radar, camera.s8);
        let [s8, s16, s32] = self.fpn.forward(fused, camera.s16, camera.s32);
        FusionFeatures { s8, s16, s32 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dropout::{Modality, ModalityDropoutConfig};
    use crate::inputs::CameraFeatures;
    use crate::testing::{params_without_gradient, uniform};

    const B: usize = 2;
    const H: usize = 8;
    const W: usize = 16;
    const CL: usize = 4;
    const CR: usize = 3;
    const CC: [usize; 3] = [6, 8, 10];

    fn config() -> FusionNeckConfig {
        FusionNeckConfig::new(CL, CR, CC, 12, 8)
    }

    fn camera(seed: u64, device: &Device) -> CameraFeatures {
        CameraFeatures {
            s8: uniform([B, CC[0], H, W], -1.0, 1.0, seed, device),
            s16: uniform([B, CC[1], H / 2, W / 2], -1.0, 1.0, seed + 1, device),
            s32: uniform([B, CC[2], H / 4, W / 4], -1.0, 1.0, seed + 2, device),
        }
    }

    fn inputs(seed: u64, device: &Device) -> FusionInputs {
        FusionInputs {
            lidar: uniform([B, CL, H, W], 0.0, 1.0, seed, device),
            radar: uniform([B, CR, H, W], 0.0, 1.0, seed + 10, device),
            camera: camera(seed + 20, device),
        }
    }

    fn data(f: FusionFeatures) -> [TensorData; 3] {
        [f.s8.into_data(), f.s16.into_data(), f.s32.into_data()]
    }

    #[test]
    fn output_shapes() {
        let device = Device::flex();
        let out = config().init(&device).forward(inputs(1, &device));
        assert_eq!(out.s8.dims(), [B, 8, H, W]);
        assert_eq!(out.s16.dims(), [B, 8, H / 2, W / 2]);
        assert_eq!(out.s32.dims(), [B, 8, H / 4, W / 4]);
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let device = Device::flex().autodiff();
        let neck = config().init(&device);
        let out = neck.forward(inputs(2, &device));
        let loss = [(out.s8, 40), (out.s16, 41), (out.s32, 42)]
            .into_iter()
            .map(|(f, seed)| (f.clone() * uniform(f.dims(), -1.0, 1.0, seed, &device)).sum())
            .reduce(|a, b| a + b)
            .unwrap();
        let grads = loss.backward();
        let (seen, bad) = params_without_gradient(&neck, &grads);
        // fusion: conv, gamma, beta, attention weight + bias; fpn: 6 convs with bias.
        assert_eq!(seen, 5 + 12);
        assert!(bad.is_empty(), "no gradient: {bad:?}");
    }

    #[test]
    fn dropped_camera_contributes_exactly_zero() {
        // Inference (running statistics) and training (batch statistics) mode.
        for device in [Device::flex(), Device::flex().autodiff()] {
            let neck = config().init(&device);
            let base = inputs(3, &device);
            let mut other = base.clone();
            other.camera = camera(99, &device);
            let a = data(neck.forward(base.clone().drop_modality(Modality::Camera)));
            let b = data(neck.forward(other.drop_modality(Modality::Camera)));
            assert_eq!(a, b);
            // …and the camera does matter when it is not dropped.
            let c = data(neck.forward(base));
            assert_ne!(a, c);
        }
    }

    #[test]
    fn per_sample_choice_zeroes_only_that_sample_and_modality() {
        let device = Device::flex();
        let x = inputs(4, &device);
        let dropped = x
            .clone()
            .drop_per_sample(&[Some(Modality::Camera), Some(Modality::Lidar)]);
        let sample = |t: &Tensor<4>, b: usize| -> Vec<f32> {
            let [_, c, h, w] = t.dims();
            t.clone()
                .slice([b..b + 1, 0..c, 0..h, 0..w])
                .into_data()
                .try_into_vec::<f32>()
                .unwrap()
        };
        let zero = |v: Vec<f32>| v.iter().all(|&x| x.to_bits() == 0);
        for t in [&dropped.camera.s8, &dropped.camera.s16, &dropped.camera.s32] {
            assert!(zero(sample(t, 0)));
            assert!(!zero(sample(t, 1)));
        }
        assert!(zero(sample(&dropped.lidar, 1)));
        assert_eq!(sample(&dropped.lidar, 0), sample(&x.lidar, 0));
        assert_eq!(sample(&dropped.radar, 0), sample(&x.radar, 0));
        assert_eq!(sample(&dropped.radar, 1), sample(&x.radar, 1));
        assert_eq!(sample(&dropped.camera.s8, 1), sample(&x.camera.s8, 1));
    }

    #[test]
    fn sampled_dropout_drives_the_neck() {
        let device = Device::flex();
        let neck = config().init(&device);
        let dropout = ModalityDropoutConfig::new().with_prob(1.0).init();
        let choices = dropout.sample_seeded(B, 5);
        let out = neck.forward(inputs(5, &device).drop_per_sample(&choices));
        assert_eq!(out.s8.dims(), [B, 8, H, W]);
    }

    #[test]
    fn zero_channels_is_an_error() {
        assert_eq!(
            FusionNeckConfig::new(CL, 0, CC, 12, 8).validate(),
            Err(FusionConfigError::ZeroChannels {
                name: "radar_channels"
            })
        );
        assert!(config().validate().is_ok());
    }
}
