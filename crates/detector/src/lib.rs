//! The stalefusion detector (paper §2.3), wired from its parts:
//!
//! - `pillars`: perspective-view PointPillar encoders for LiDAR and radar;
//! - `yolox`: the YOLOX-PAFPN image backbone;
//! - `fusion`: dynamic fusion + FPN and feature-level modality dropout;
//! - `dino`: the DINO head (deformable encoder, mixed query selection, contrastive
//!   denoising, decoder with 2D and 3D heads), its criterion and post-processing.
//!
//! [`ModelConfig`] is the TOML description (presets `tiny`, `small`, `paper` in
//! `configs/model/`); [`ModelConfig::resolve`] turns it into the [`DetectorConfig`] that
//! builds a [`Detector`] for the data pipeline's [`InputLayout`]. [`io`] saves and loads
//! weights with their config; [`flops`] counts the multiply-adds of a forward pass.

pub mod config;
pub mod dense;
pub mod error;
pub mod flops;
pub mod io;
pub mod model;
pub mod targets;

pub use config::{DetectorConfig, InputLayout, ModelConfig, PRESETS};
pub use error::DetectorError;
pub use model::{Detector, ForwardOptions};
pub use targets::image_targets;
