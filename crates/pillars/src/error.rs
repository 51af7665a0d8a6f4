//! Errors of an invalid pillar encoder configuration.

use thiserror::Error;

/// Why a [`PillarEncoderConfig`](crate::PillarEncoderConfig) cannot build an encoder.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum PillarsConfigError {
    /// `in_features` is zero.
    #[error("pillar encoder: in_features must be > 0")]
    NoInputFeatures,
    /// `widths` is empty.
    #[error("pillar encoder: widths must name at least one PFN layer")]
    NoLayers,
    /// A PFN layer width is zero.
    #[error("pillar encoder: PFN layer {layer} has width 0")]
    ZeroWidth {
        /// Index of the offending layer.
        layer: usize,
    },
    /// The pillar grid has a zero side.
    #[error("pillar encoder: grid must be non-empty, got {grid_h} x {grid_w}")]
    EmptyGrid {
        /// Grid rows (`H/8`).
        grid_h: usize,
        /// Grid columns (`W/8`).
        grid_w: usize,
    },
    /// `input_scale` is neither empty nor one factor per input feature.
    #[error("pillar encoder: input_scale has {got} factors for {in_features} input features")]
    InputScale {
        /// Factors given.
        got: usize,
        /// Input features `D`.
        in_features: usize,
    },
}
