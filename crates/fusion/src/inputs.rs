//! The fusion inputs (one backbone output per modality) and how a modality is dropped from them.

use burn::prelude::*;

use crate::dropout::Modality;

/// The image backbone's multi-scale features (the `yolox` crate's `YoloxFeatures`).
#[derive(Debug, Clone)]
pub struct CameraFeatures {
    /// Stride 8, `[B, C_8, h, w]`.
    pub s8: Tensor<4>,
    /// Stride 16, `[B, C_16, h/2, w/2]`.
    pub s16: Tensor<4>,
    /// Stride 32, `[B, C_32, h/4, w/4]`.
    pub s32: Tensor<4>,
}

/// Every backbone output the fusion neck consumes.
#[derive(Debug, Clone)]
pub struct FusionInputs {
    /// LiDAR pillar features, `[B, C_L, h, w]`.
    pub lidar: Tensor<4>,
    /// Radar pillar features, `[B, C_R, h, w]`.
    pub radar: Tensor<4>,
    /// Camera features at strides 8, 16 and 32.
    pub camera: CameraFeatures,
}

/// `x` with the samples where `dropped[b]` is true set to exactly `+0.0`.
fn zero_samples(x: Tensor<4>, dropped: &[bool]) -> Tensor<4> {
    if !dropped.iter().any(|&d| d) {
        return x;
    }
    let shape = x.dims();
    assert_eq!(shape[0], dropped.len(), "one dropout choice per sample");
    let mask =
        Tensor::<1, Bool>::from_data(TensorData::new(dropped.to_vec(), [shape[0]]), &x.device())
            .reshape([shape[0], 1, 1, 1])
            .expand(shape);
    x.mask_fill(mask, 0.0)
}

impl FusionInputs {
    /// Batch size `B`.
    pub fn batch_size(&self) -> usize {
        self.lidar.dims()[0]
    }

    /// Drops one modality per sample: `choices[b] = Some(m)` zeroes modality `m` of sample `b`,
    /// `None` keeps the sample whole (training-time [`ModalityDropout`](crate::ModalityDropout)).
    ///
    /// What "dropped" zeroes: [`Modality::Lidar`] the LiDAR pillar map, [`Modality::Radar`] the
    /// radar pillar map, [`Modality::Camera`] **all three** camera maps (`s8`, `s16` and `s32`),
    /// so a dropped camera contributes nothing to the fusion or to the FPN's coarse levels.
    /// Zeroed values are exactly `+0.0` (written, not multiplied, so even a NaN is removed).
    ///
    /// # Panics
    /// If `choices.len()` differs from the batch size.
    pub fn drop_per_sample(self, choices: &[Option<Modality>]) -> Self {
        assert_eq!(
            choices.len(),
            self.batch_size(),
            "one dropout choice per sample"
        );
        let pick = |m: Modality| -> Vec<bool> { choices.iter().map(|&c| c == Some(m)).collect() };
        let camera = pick(Modality::Camera);
        Self {
            lidar: zero_samples(self.lidar, &pick(Modality::Lidar)),
            radar: zero_samples(self.radar, &pick(Modality::Radar)),
            camera: CameraFeatures {
                s8: zero_samples(self.camera.s8, &camera),
                s16: zero_samples(self.camera.s16, &camera),
                s32: zero_samples(self.camera.s32, &camera),
            },
        }
    }

    /// Drops `modality` from every sample (inference, the paper's Exp. 3 "dropout camera in
    /// inference"); see [`drop_per_sample`](Self::drop_per_sample) for what is zeroed.
    pub fn drop_modality(self, modality: Modality) -> Self {
        let choices = vec![Some(modality); self.batch_size()];
        self.drop_per_sample(&choices)
    }
}
