//! Errors of an invalid fusion configuration.

use thiserror::Error;

/// Why a fusion configuration cannot build its module.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FusionConfigError {
    /// A channel count is zero.
    #[error("fusion: channel count `{name}` must be > 0")]
    ZeroChannels {
        /// The config field.
        name: &'static str,
    },
    /// A modality name that is not `lidar`, `radar` or `camera`.
    #[error("fusion: unknown modality `{0}` (expected lidar, radar or camera)")]
    UnknownModality(String),
    /// The dropout probability is outside `[0, 1]`.
    #[error("fusion: modality dropout probability must be in [0, 1], got {prob}")]
    BadProbability {
        /// The probability given.
        prob: f64,
    },
}

/// `Err(ZeroChannels)` for the first named count that is zero.
pub(crate) fn check_channels(counts: &[(&'static str, usize)]) -> Result<(), FusionConfigError> {
    match counts.iter().find(|(_, c)| *c == 0) {
        Some(&(name, _)) => Err(FusionConfigError::ZeroChannels { name }),
        None => Ok(()),
    }
}
