//! What the DINO head returns and what its criterion and post-processing consume.
//!
//! Shared vocabulary of the head ([`crate::head`]), the criterion ([`crate::criterion`]) and
//! post-processing ([`crate::postprocess`]).

use burn::tensor::Tensor;

/// Values of an encoded 3D target, see [`crate::box3d`]:
/// `[x/z, y/z, ln z, ln l, ln w, ln h, sin ry, cos ry, vx/s_v, vy/s_v, vz/s_v]`
/// (camera frame at `T_C`, OpenCV axes: x right, y down, z forward).
pub const BOX3_ENCODED: usize = 11;

/// One set of predictions: a decoder layer, the encoder proposals or the denoising queries.
#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// `[B, Q, K]` class logits (sigmoid per class, no background class).
    pub logits: Tensor<3>,
    /// `[B, Q, 4]` boxes `(cx, cy, w, h)` normalized by the image size, in `0..1` (after
    /// the sigmoid).
    pub boxes: Tensor<3>,
    /// `[B, Q, BOX3_ENCODED]` encoded 3D boxes and velocities ([`crate::box3d`]); `None` for
    /// the encoder proposals, which have no 3D head.
    pub boxes3d: Option<Tensor<3>>,
}

/// How the denoising queries are laid out (DINO's `dn_meta`).
///
/// There are `groups` groups of `group_size = 2 · max_gt` queries, group `g` occupying
/// indices `g · group_size .. (g + 1) · group_size` of the denoising part. In every group the
/// first `max_gt` queries are the **positive** (slightly noised) copies of the ground truth,
/// the next `max_gt` the **negative** (strongly noised) copies; slot `i` of either half is
/// the noised copy of ground-truth object `i` of its image. Slots `i >= num_gt[b]` are
/// padding for image `b` and take no loss.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DnMeta {
    /// Number of denoising groups.
    pub groups: usize,
    /// The largest number of (non-ignored) ground-truth objects of an image in the batch.
    pub max_gt: usize,
    /// Ground-truth objects used per image (the first `num_gt[b]` of its
    /// [`ImageTargets`] with `ignore == false`, in order).
    pub num_gt: Vec<usize>,
}

impl DnMeta {
    /// Queries per group, `2 · max_gt`.
    pub fn group_size(&self) -> usize {
        2 * self.max_gt
    }

    /// Total denoising queries, `groups · 2 · max_gt`.
    pub fn num_queries(&self) -> usize {
        self.groups * self.group_size()
    }
}

/// The denoising predictions of every decoder layer and their layout.
#[derive(Debug, Clone)]
pub struct DnOutput {
    /// One per decoder layer, `[B, N_dn, ·]` each.
    pub layers: Vec<HeadOutput>,
    /// The layout of the `N_dn` queries.
    pub meta: DnMeta,
}

/// Everything the head predicts in one forward pass.
#[derive(Debug, Clone)]
pub struct DinoOutput {
    /// The matching queries' predictions after every decoder layer; the last is the final
    /// prediction (the auxiliary losses use the others).
    pub layers: Vec<HeadOutput>,
    /// The encoder's top-K proposals (two-stage / mixed query selection; DINO's
    /// `interm_outputs`), for their auxiliary loss.
    pub encoder: HeadOutput,
    /// The denoising queries' predictions, present when the forward pass was given targets
    /// and denoising is enabled (training).
    pub dn: Option<DnOutput>,
}

impl DinoOutput {
    /// The final prediction (the last decoder layer).
    pub fn last(&self) -> &HeadOutput {
        self.layers
            .last()
            .expect("a DINO head has at least one decoder layer")
    }
}

/// The ground truth of one image, host side (denoising and the criterion).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ImageTargets {
    /// Class index of every object.
    pub labels: Vec<usize>,
    /// `(cx, cy, w, h)` normalized by the image size.
    pub boxes: Vec<[f32; 4]>,
    /// Raw 3D box and velocity of every object, camera frame:
    /// `[x, y, z, l, w, h, sin ry, cos ry, vx, vy, vz]` (m, m/s) — encode with
    /// [`crate::box3d::encode`].
    pub boxes3d: Vec<[f32; BOX3_ENCODED]>,
    /// Objects that are neither positives nor negatives (never a miss, never a false
    /// positive).
    pub ignore: Vec<bool>,
}

impl ImageTargets {
    /// Number of objects (ignored ones included).
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// No objects at all.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
}
