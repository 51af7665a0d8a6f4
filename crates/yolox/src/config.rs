//! The YOLOX backbone configuration: depth/width multipliers, presets and the one place where
//! channel counts and repeat numbers are derived from them.

use burn::prelude::*;
use thiserror::Error;

/// Named depth/width presets of the YOLOX family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YoloxPreset {
    /// YOLOX-Nano: depth 0.33, width 0.25, depthwise-separable convolutions.
    Nano,
    /// YOLOX-Tiny: depth 0.33, width 0.375.
    Tiny,
    /// YOLOX-S: depth 0.33, width 0.5 (the paper-size backbone).
    S,
}

impl YoloxPreset {
    /// All presets, smallest first.
    pub const ALL: [YoloxPreset; 3] = [YoloxPreset::Nano, YoloxPreset::Tiny, YoloxPreset::S];

    /// The preset's configuration.
    pub fn config(self) -> YoloxConfig {
        match self {
            YoloxPreset::Nano => YoloxConfig::new(0.33, 0.25).with_depthwise(true),
            YoloxPreset::Tiny => YoloxConfig::new(0.33, 0.375),
            YoloxPreset::S => YoloxConfig::new(0.33, 0.5),
        }
    }
}

/// Configuration of a [`Yolox`](crate::Yolox) backbone (CSPDarknet + PAFPN).
#[derive(Config, Debug)]
pub struct YoloxConfig {
    /// Depth multiplier: scales the number of bottlenecks per CSP layer.
    pub depth: f64,
    /// Width multiplier: scales every channel count.
    pub width: f64,
    /// Depthwise-separable 3x3 convolutions (YOLOX-Nano).
    #[config(default = false)]
    pub depthwise: bool,
    /// Image channels.
    #[config(default = 3)]
    pub in_channels: usize,
}

/// Why a [`YoloxConfig`] cannot build a backbone.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum YoloxConfigError {
    /// A multiplier is not a finite positive number.
    #[error("yolox: depth and width must be finite and > 0, got depth {depth}, width {width}")]
    BadMultiplier {
        /// The depth multiplier.
        depth: f64,
        /// The width multiplier.
        width: f64,
    },
    /// The width is so small that a layer has no channel.
    #[error("yolox: width {width} gives {base} stem channels; need at least 2")]
    TooNarrow {
        /// The width multiplier.
        width: f64,
        /// `⌊64 · width⌋`.
        base: usize,
    },
    /// The darknet's outputs `⌊64·w⌋·[4, 8, 16]` differ from the PAFPN's expected
    /// `⌊[256, 512, 1024]·w⌋` (YOLOX would fail at run time; pick another width).
    #[error("yolox: width {width}: darknet gives {darknet:?} channels, PAFPN expects {pafpn:?}")]
    ChannelMismatch {
        /// The width multiplier.
        width: f64,
        /// Darknet output channels.
        darknet: [usize; 3],
        /// PAFPN input channels.
        pafpn: [usize; 3],
    },
    /// The image has no channel.
    #[error("yolox: in_channels must be > 0")]
    NoInputChannels,
}

/// Channel counts and repeat numbers derived from a [`YoloxConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct YoloxChannels {
    /// Stem output channels `⌊64 · width⌋`.
    pub base: usize,
    /// Bottlenecks in the dark2 and dark5 CSP layers, `max(round(3 · depth), 1)`; dark3 and dark4
    /// have three times as many (the YOLOX pattern `[1, 3, 3, 1] · depth`).
    pub base_depth: usize,
    /// Bottlenecks in each PAFPN CSP layer, `max(round(3 · depth), 1)`.
    pub pafpn_depth: usize,
    /// Output channels at strides 8, 16, 32: `⌊[256, 512, 1024] · width⌋`.
    pub out: [usize; 3],
}

impl YoloxConfig {
    /// Checks the configuration; [`init`](Self::init) panics with this error otherwise.
    pub fn validate(&self) -> Result<(), YoloxConfigError> {
        self.channels().map(|_| ())
    }

    /// Channel counts and repeat numbers (the only place they are computed).
    pub fn channels(&self) -> Result<YoloxChannels, YoloxConfigError> {
        let (depth, width) = (self.depth, self.width);
        if !(depth.is_finite() && depth > 0.0 && width.is_finite() && width > 0.0) {
            return Err(YoloxConfigError::BadMultiplier { depth, width });
        }
        if self.in_channels == 0 {
            return Err(YoloxConfigError::NoInputChannels);
        }
        let base = (64.0 * width) as usize;
        if base < 2 {
            return Err(YoloxConfigError::TooNarrow { width, base });
        }
        let darknet = [4 * base, 8 * base, 16 * base];
        let pafpn = [256.0, 512.0, 1024.0].map(|c: f64| (c * width) as usize);
        if darknet != pafpn {
            return Err(YoloxConfigError::ChannelMismatch {
                width,
                darknet,
                pafpn,
            });
        }
        let repeats = ((3.0 * depth).round() as usize).max(1);
        Ok(YoloxChannels {
            base,
            base_depth: repeats,
            pafpn_depth: repeats,
            out: pafpn,
        })
    }

    /// Output channels at strides 8, 16 and 32.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn out_channels(&self) -> [usize; 3] {
        self.channels().unwrap_or_else(|err| panic!("{err}")).out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preset_channels_follow_the_yolox_formula() {
        let expect = [
            (YoloxPreset::Nano, 16, [64, 128, 256]),
            (YoloxPreset::Tiny, 24, [96, 192, 384]),
            (YoloxPreset::S, 32, [128, 256, 512]),
        ];
        for (preset, base, out) in expect {
            let ch = preset.config().channels().unwrap();
            assert_eq!(ch.base, base, "{preset:?}");
            assert_eq!(ch.out, out, "{preset:?}");
            assert_eq!((ch.base_depth, ch.pafpn_depth), (1, 1), "{preset:?}");
        }
        // YOLOX-L: depth 1.0 gives 3 bottlenecks (9 in dark3/dark4).
        let l = YoloxConfig::new(1.0, 1.0).channels().unwrap();
        assert_eq!((l.base_depth, l.out), (3, [256, 512, 1024]));
    }

    #[test]
    fn invalid_configs_are_errors() {
        assert!(matches!(
            YoloxConfig::new(0.0, 0.5).validate(),
            Err(YoloxConfigError::BadMultiplier { .. })
        ));
        assert!(matches!(
            YoloxConfig::new(0.33, 0.01).validate(),
            Err(YoloxConfigError::TooNarrow { .. })
        ));
        // ⌊64·0.3⌋·4 = 76 = ⌊256·0.3⌋, but ⌊64·0.3⌋·16 = 304 ≠ ⌊1024·0.3⌋ = 307.
        assert!(matches!(
            YoloxConfig::new(0.33, 0.3).validate(),
            Err(YoloxConfigError::ChannelMismatch { .. })
        ));
        assert!(matches!(
            YoloxConfig::new(0.33, 0.5).with_in_channels(0).validate(),
            Err(YoloxConfigError::NoInputChannels)
        ));
    }
}
