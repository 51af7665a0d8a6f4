//! YOLOX image backbone of stalefusion: CSPDarknet + PAFPN (Ge et al. 2021, "YOLOX: Exceeding
//! YOLO Series in 2021"; paper §2.3 "YoloXPAFPN").
//!
//! `image [B, 3, H, W] → stem (Focus) → dark2 → dark3 → dark4 → dark5 (SPP) → PAFPN →`
//! [`YoloxFeatures`] at strides 8, 16 and 32 with `[256, 512, 1024]·width` channels.
//! Depth and width multipliers come from [`YoloxConfig`]; presets: [`YoloxPreset`].
//!
//! Depends only on `burn`; knows nothing of the other modalities.

mod blocks;
mod bottleneck;
mod config;
mod darknet;
/// The fused batch norm + activation of [`BaseConv`], re-exported from `stalefusion-kernels`.
pub use stalefusion_kernels::norm_act as fused;
mod pafpn;
mod params;
mod yolox;

pub use blocks::{BaseConv, BaseConvConfig, SpatialConv, SpatialConvConfig};
pub use bottleneck::{
    Bottleneck, BottleneckConfig, CspLayer, CspLayerConfig, SppBottleneck, SppBottleneckConfig,
};
pub use config::{YoloxChannels, YoloxConfig, YoloxConfigError, YoloxPreset};
pub use darknet::{CspDarknet, DarknetFeatures, Focus};
pub use pafpn::{Pafpn, YoloxFeatures};
pub use params::trainable_params;
pub use stalefusion_kernels::resample::upsample_nearest_2x;
pub use yolox::Yolox;

#[cfg(test)]
mod testing;
