//! Perspective-view PointPillar encoder of stalefusion (paper §2.3, Lang et al. 2019).
//!
//! A *pillar* is the camera frustum behind one stride-8 image cell, so the pillar grid is the
//! `H/8 x W/8` grid of the image backbone's stride-8 map. The LiDAR and the radar each get their
//! own [`PillarEncoder`] (separate weights, separate [`PillarEncoderConfig`]).
//!
//! Inputs are dense and padded: `points: [B, P, N, D]` with `P = (H/8)·(W/8)` pillars in
//! row-major order (`p = row · (W/8) + col`), at most `N` points per pillar and `D` augmented
//! point features (e.g. x, y, z, intensity or rcs, `dt`, offsets to the pillar centre), plus a
//! `mask: [B, P, N]` (1 = real point, 0 = padding). The `data` crate's pillar binning produces
//! exactly these padded per-cell arrays; this crate never sees raw point clouds.
//!
//! Depends on `burn` and, for the fused batch norm + ReLU of the PFN layers,
//! `stalefusion-kernels`.

mod encoder;
mod error;
mod pfn;

pub use encoder::{PillarEncoder, PillarEncoderConfig};
pub use error::PillarsConfigError;
pub use pfn::{PfnLayer, PfnLayerConfig, masked_max};

#[cfg(test)]
mod testing;
