//! DINO-style detection head parts for stalefusion (first part: the operators and the
//! training-side matching; encoder, query selection, denoising and decoder come later).
//!
//! - [`deform_attn`]: multi-scale deformable attention, composed from Burn ops (the reference,
//!   any device) and as a fused Flex op with a hand-written backward;
//! - [`boxes`]: box conversions, IoU and generalized IoU;
//! - [`loss`]: sigmoid focal loss, L1 and GIoU box losses;
//! - [`matcher`]: the Hungarian matcher (focal class cost + L1 + GIoU, optional 3D L1).
//!
//! Depends on Burn, `lsap` (assignment), `rayon` (the fused kernel's threads) and `thiserror`;
//! it never opens a file.

pub mod boxes;
pub mod deform_attn;
pub mod loss;
pub mod matcher;
pub mod output;

pub use deform_attn::{LevelShapes, ms_deform_attn, ms_deform_attn_composed, ms_deform_attn_fused};
pub use matcher::{HungarianMatcher, MatcherConfig};
pub use output::{BOX3_ENCODED, DinoOutput, DnMeta, DnOutput, HeadOutput, ImageTargets};
