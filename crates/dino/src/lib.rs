//! DINO-style detection head for stalefusion: the deformable transformer head and its
//! training-side matching and losses.
//!
//! - [`head`]: the [`DinoHead`] wiring input projection, [`encoder`], [`query_selection`],
//!   [`denoising`] and [`decoder`] (with [`position`] embeddings and [`mlp`] heads);
//! - [`deform_attn`]: multi-scale deformable attention, composed from Burn ops (the reference,
//!   any device) and as a fused Flex op with a hand-written backward;
//! - [`depth`]: the sensor-point depth map that starts the 3D head's depth;
//! - [`boxes`]: box conversions, IoU and generalized IoU;
//! - [`loss`]: sigmoid focal loss, L1 and GIoU box losses;
//! - [`matcher`]: the Hungarian matcher (focal class cost + L1 + GIoU, optional 3D L1);
//! - [`criterion`]: the training losses over every decoder layer, the encoder proposals and
//!   the denoising groups; [`box3d`]: the encoding of the 3D targets;
//! - [`postprocess`]: top-k detections and their conversion to `geom::Detection`;
//! - [`output`]: the types the head returns and the criterion consumes.
//!
//! Depends on Burn, `lsap` (assignment), `rayon` (the fused kernel's threads), `rand` (the
//! denoising noise, seeded) and `thiserror`; it never opens a file.

pub mod box3d;
pub mod boxes;
pub mod criterion;
pub mod decoder;
pub mod deform_attn;
pub mod denoising;
pub mod depth;
pub mod encoder;
pub mod head;
pub mod loss;
pub mod matcher;
pub mod mlp;
pub mod output;
pub mod position;
pub mod postprocess;
pub mod query_selection;

pub use criterion::{Criterion, CriterionConfig, Losses};
pub use decoder::Center3d;
pub use deform_attn::{LevelShapes, ms_deform_attn, ms_deform_attn_composed, ms_deform_attn_fused};
pub use depth::DepthMap;
pub use head::{DinoConfigError, DinoHead, DinoHeadConfig};
pub use matcher::{HungarianMatcher, MatcherConfig};
pub use output::{BOX3_ENCODED, DinoOutput, DnMeta, DnOutput, HeadOutput, ImageTargets};
pub use postprocess::{PostprocessConfig, RawDetection, postprocess, to_detection};

/// A float tensor's values on the host (detached), for the host-side matching, losses'
/// logging and post-processing.
pub(crate) fn host<const D: usize>(t: burn::tensor::Tensor<D>) -> Vec<f32> {
    t.detach()
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("dino: float tensor values")
}
