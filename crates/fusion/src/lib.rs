//! Mid-level sensor fusion of stalefusion (paper §2.3).
//!
//! ```text
//! LiDAR pillars [B, C_L, h, w] ─┐
//! radar pillars [B, C_R, h, w] ─┼─ ModalityDropout ─► DynamicFusion ─► fused [B, C_F, h, w] ─┐
//! camera s8     [B, C_8, h, w] ─┘   (training: 20 %,                                         ├─► FPN ─► s8, s16, s32
//! camera s16, s32 ─────────────────  one modality per sample)  ──────────────────────────────┘     [B, C_O, ·, ·]
//! ```
//!
//! `(h, w) = (H/8, W/8)` of the camera image. [`DynamicFusion`] is BEVFusion's dynamic fusion
//! (Liang et al. 2022): concat → 3x3 conv + BN + ReLU → channel attention. [`FusionFpn`] (Lin et
//! al. 2017) takes the fused stride-8 map and the image backbone's stride-16/32 maps.
//! [`ModalityDropout`] (CramNet, Hwang et al. 2022) zeroes one modality's backbone output.
//!
//! Depends on `burn`, `rand` and, for the fused batch norm + ReLU of [`DynamicFusion`],
//! `stalefusion-kernels`; the backbones that produce the inputs live in the
//! `pillars` and `yolox` crates, and the detector crate wires them together.

mod dropout;
mod dynamic;
mod error;
mod fpn;
mod inputs;
mod neck;

pub use dropout::{Modality, ModalityDropout, ModalityDropoutConfig};
pub use dynamic::{DynamicFusion, DynamicFusionConfig};
pub use error::FusionConfigError;
pub use fpn::{FusionFpn, FusionFpnConfig};
pub use inputs::{CameraFeatures, FusionInputs};
pub use neck::{FusionFeatures, FusionNeck, FusionNeckConfig};

#[cfg(test)]
mod testing;
