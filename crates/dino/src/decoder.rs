//! The deformable decoder with iterative box refinement and "look forward twice" (DINO
//! §3.4), and the prediction heads shared by all its layers.
//!
//! Layer `l` refines queries `q` with reference boxes `b_{l-1}` (in `0..1`):
//! - `pos = MLP(sine(b_{l-1}))` (DINO's `ref_point_head`, `2d → d → d`);
//! - self-attention `q = LN(q + MHA(q + pos, q + pos, q))` under the denoising mask;
//! - deformable cross-attention into the encoder memory around the box,
//!   `q = LN(q + MSDA(q + pos, b_{l-1}, memory))`, sampling at `c + Δp / P · wh / 2`;
//! - `q = LN(q + FFN(q))`.
//!
//! The heads read `h_l = LN(q)`: class logits `Linear(d, K_c)` (bias at the focal prior),
//! 2D box offset `Δb_l = MLP(h_l)` (3 layers, last zero-initialized), encoded 3D box
//! `MLP(h_l)` (3 layers, [`BOX3_ENCODED`] outputs; how its centre is placed is
//! [`Center3d`]). With `b'_l = σ(Δb_l + σ⁻¹(b_{l-1}))`
//! the next layer's reference is `b_l = detach(b'_l)`, while the box **predicted** at layer `l`
//! is `σ(Δb_l + σ⁻¹(b'_{l-1}))` with the undetached `b'_{l-1}`: layer `l`'s loss also trains
//! the refinement of layer `l-1` (look forward twice).
//! Unlike the reference code, which refines the next reference from the un-normalized layer
//! output and predicts from the normalized one, one `Δb_l = MLP(h_l)` serves both (the
//! formulation of the paper's Fig. 6).
//!
//! The denoising queries run before the matching ones; both share every weight. Because
//! the mask hides all denoising queries from the matching ones, the matching queries'
//! self-attention is computed over the matching keys alone and every other op runs on the
//! two parts separately: the matching outputs are then bit-identical with or without
//! denoising (a masked key has weight exactly 0, so this equals the masked softmax over all
//! `N_dn + Q` keys), and the matching attention costs `Q²`, not `(N_dn + Q)²`.

use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

use crate::deform_attn::LevelShapes;
use crate::depth::DepthMap;
use crate::encoder::{Ffn, MsDeformAttn, MsDeformAttnConfig, Reference, post_norm_ffn};
use crate::mlp::{Mlp, MlpConfig};
use crate::output::{BOX3_ENCODED, HeadOutput};
use crate::position::{inverse_sigmoid, sine_embedding_boxes};
use crate::query_selection::class_head;

/// How the 3D head places a box's centre (`x/z, y/z, ln z` of [`crate::box3d`]); written
/// `"absolute"` / `"reference"` in configs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Center3d {
    /// Regressed from the query state alone, which carries no image position: the centre is
    /// the 3D head's first three outputs as they are (models saved before [`Self::Reference`]).
    Absolute,
    /// Anchored to the query (MonoDETR-style): the projected centre is the layer's predicted
    /// 2D box `(c, wh)` (detached) plus `wh ⊙ (o_0, o_1)` in normalized image coordinates,
    /// back-projected with the camera's intrinsics, `x/z = (u − c_x/W) / (f_x/W)`; the log
    /// depth is refined layer to layer like the 2D box, `ln z_l = detach(ln z_{l-1}) + o_2`
    /// from a prior `ln z_0` (the data's typical depth).
    Reference,
}

/// Configuration of the [`Decoder`].
#[derive(Config, Debug)]
pub struct DecoderConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Attention heads `M` (self- and cross-attention).
    pub num_heads: usize,
    /// Feature levels `L` of the memory.
    pub num_levels: usize,
    /// Sampling points `P` of the cross-attention.
    pub num_points: usize,
    /// Hidden width of the feed-forward network.
    pub ffn_dim: usize,
    /// Number of layers.
    pub num_layers: usize,
    /// Object classes `K_c`.
    pub num_classes: usize,
    /// How the 3D centre is placed.
    #[config(default = "Center3d::Reference")]
    pub center3d: Center3d,
    /// The depth prior `z_0` of [`Center3d::Reference`], metres.
    #[config(default = 40.0)]
    pub depth_prior_m: f32,
    /// With a depth map: every layer reads it under its own predicted 2D box and regresses
    /// `ln z_l = map(b_l) + o_2` from there; off, the map is read once under the initial
    /// reference box and each layer refines the previous layer's depth.
    #[config(default = false)]
    pub depth_per_layer: bool,
}

impl DecoderConfig {
    /// Builds the decoder and its heads on `device`.
    pub fn init(&self, device: &Device) -> Decoder {
        let d = self.d_model;
        let layer = || DecoderLayer {
            // No key bias: a bias on the keys adds the same `q·b` to every score of a row,
            // which the softmax cancels, so it could never receive a gradient.
            self_attn: MultiHeadAttentionConfig::new(d, self.num_heads)
                .with_dropout(0.0)
                .with_key_bias(false)
                .init(device),
            norm2: LayerNormConfig::new(d).init(device),
            cross_attn: MsDeformAttnConfig::new(
                d,
                self.num_heads,
                self.num_levels,
                self.num_points,
            )
            .init(device),
            norm1: LayerNormConfig::new(d).init(device),
            ffn: Ffn::new(d, self.ffn_dim, device),
            norm3: LayerNormConfig::new(d).init(device),
        };
        Decoder {
            layers: (0..self.num_layers).map(|_| layer()).collect(),
            ref_point_head: MlpConfig::new(2 * d, d, d, 2).init(device),
            norm: LayerNormConfig::new(d).init(device),
            class_head: class_head(d, self.num_classes, device),
            box_head: MlpConfig::new(d, d, 4, 3).with_zero_last(true).init(device),
            box3d_head: MlpConfig::new(d, d, BOX3_ENCODED, 3).init(device),
            d_model: d,
            center3d_from_reference: self.center3d == Center3d::Reference,
            ln_depth_prior: self.depth_prior_m.max(crate::box3d::MIN_DEPTH).ln(),
            depth_per_layer: self.depth_per_layer,
        }
    }
}

/// One set of decoder queries: content `[B, N, d]` and reference boxes `[B, N, 4]` in
/// inverse-sigmoid space (constants: detached proposals or noised ground truth).
#[derive(Debug, Clone)]
pub struct DecoderQueries {
    /// `[B, N, d]` content queries.
    pub content: Tensor<3>,
    /// `[B, N, 4]` initial reference boxes, inverse-sigmoid space.
    pub reference_unsig: Tensor<3>,
}

/// The predictions of every decoder layer.
#[derive(Debug, Clone)]
pub struct DecoderOutput {
    /// The matching queries, one per layer.
    pub layers: Vec<HeadOutput>,
    /// The denoising queries, one per layer, when given.
    pub dn_layers: Option<Vec<HeadOutput>>,
}

/// One decoder layer, see the [module docs](self).
#[derive(Module, Debug)]
pub struct DecoderLayer {
    self_attn: MultiHeadAttention,
    norm2: LayerNorm,
    cross_attn: MsDeformAttn,
    norm1: LayerNorm,
    ffn: Ffn,
    norm3: LayerNorm,
}

/// The running state of one part (matching or denoising) of the queries.
#[derive(Debug, Clone)]
struct Part {
    tgt: Tensor<3>,
    /// `b_{l-1}`, detached, in `0..1`.
    reference: Tensor<3>,
    /// `b'_{l-1}`, undetached (layer 0: the initial reference).
    reference_undetached: Tensor<3>,
    /// `[B, N, 1]` `ln z_{l-1}`, detached (layer 0: the prior), of [`Center3d::Reference`].
    ln_depth: Tensor<3>,
}

impl DecoderLayer {
    /// Self-attention of the matching queries among themselves and of the denoising queries
    /// over `[denoising, matching]` under `dn_mask` (`[B, N_dn, N_dn + Q]`, `true` = hidden).
    fn self_attention(
        &self,
        matching: (Tensor<3>, Tensor<3>),
        dn: Option<(Tensor<3>, Tensor<3>, Tensor<3, Bool>)>,
    ) -> (Tensor<3>, Option<Tensor<3>>) {
        let (m_tgt, m_pos) = matching;
        let m_q = m_tgt.clone() + m_pos;
        let dn_out = dn.map(|(tgt, pos, mask)| {
            let q = tgt.clone() + pos;
            let keys = Tensor::cat(vec![q.clone(), m_q.clone()], 1);
            let values = Tensor::cat(vec![tgt.clone(), m_tgt.clone()], 1);
            let ctx = self
                .self_attn
                .forward(MhaInput::new(q, keys, values).mask_attn(mask))
                .context;
            self.norm2.forward(tgt + ctx)
        });
        let ctx = self
            .self_attn
            .forward(MhaInput::new(m_q.clone(), m_q, m_tgt.clone()))
            .context;
        (self.norm2.forward(m_tgt + ctx), dn_out)
    }

    /// Cross-attention and FFN of one part.
    fn cross_and_ffn(
        &self,
        tgt: Tensor<3>,
        pos: Tensor<3>,
        reference: Tensor<3>,
        memory: Tensor<3>,
        shapes: &LevelShapes,
    ) -> Tensor<3> {
        let attn = self.cross_attn.forward(
            tgt.clone() + pos,
            Reference::Boxes(reference),
            memory,
            shapes,
        );
        post_norm_ffn(&self.norm1, &self.ffn, &self.norm3, tgt, attn)
    }
}

/// The decoder and its shared heads, see the [module docs](self).
#[derive(Module, Debug)]
pub struct Decoder {
    layers: Vec<DecoderLayer>,
    ref_point_head: Mlp,
    norm: LayerNorm,
    class_head: Linear,
    box_head: Mlp,
    box3d_head: Mlp,
    d_model: usize,
    center3d_from_reference: bool,
    ln_depth_prior: f32,
    depth_per_layer: bool,
}

impl Decoder {
    /// Runs the layers over `memory [B, S, d]` (levels `shapes`). `dn` carries the denoising
    /// queries and their mask `[B, N_dn, N_dn + Q]` (the denoising rows of the full mask).
    /// `intrinsics [B, 4]` (`fx/W, fy/H, cx/W, cy/H`) back-project [`Center3d::Reference`]
    /// centres; with a `depth` map, a query's `ln z_0` is the map's value under its initial
    /// reference box instead of the prior.
    pub fn forward(
        &self,
        matching: DecoderQueries,
        dn: Option<(DecoderQueries, Tensor<3, Bool>)>,
        memory: Tensor<3>,
        shapes: &LevelShapes,
        intrinsics: Tensor<2>,
        depth: Option<&DepthMap>,
    ) -> DecoderOutput {
        let camera = intrinsics.unsqueeze_dim::<3>(1);
        let start = |q: DecoderQueries| {
            let reference = sigmoid(q.reference_unsig).detach();
            let [b, n, _] = reference.dims();
            let ln_depth = match depth {
                Some(map) => map.at(reference.clone()),
                None => Tensor::full([b, n, 1], self.ln_depth_prior, &memory.device()),
            };
            Part {
                tgt: q.content,
                reference_undetached: reference.clone(),
                reference,
                ln_depth,
            }
        };
        let mut m = start(matching);
        let (mut d, mask) = match dn {
            Some((q, mask)) => (Some(start(q)), Some(mask)),
            None => (None, None),
        };
        let mut layers = Vec::with_capacity(self.layers.len());
        let mut dn_layers = d.as_ref().map(|_| Vec::with_capacity(self.layers.len()));
        for layer in &self.layers {
            let m_pos = self.query_pos(m.reference.clone());
            let d_pos = d.as_ref().map(|d| self.query_pos(d.reference.clone()));
            let dn_in = match (&d, &d_pos, &mask) {
                (Some(d), Some(pos), Some(mask)) => {
                    Some((d.tgt.clone(), pos.clone(), mask.clone()))
                }
                _ => None,
            };
            let (m_tgt, d_tgt) = layer.self_attention((m.tgt.clone(), m_pos.clone()), dn_in);
            m.tgt = layer.cross_and_ffn(m_tgt, m_pos, m.reference.clone(), memory.clone(), shapes);
            let (out, next) = self.predict(&m, &camera, depth);
            layers.push(out);
            m.advance(next);
            if let (Some(d), Some(d_tgt), Some(d_pos), Some(dn_layers)) =
                (d.as_mut(), d_tgt, d_pos, dn_layers.as_mut())
            {
                d.tgt =
                    layer.cross_and_ffn(d_tgt, d_pos, d.reference.clone(), memory.clone(), shapes);
                let (out, next) = self.predict(d, &camera, depth);
                dn_layers.push(out);
                d.advance(next);
            }
        }
        DecoderOutput { layers, dn_layers }
    }

    /// `ln z_0` of a query without a depth map (`ln depth_prior_m`).
    pub(crate) fn ln_depth_prior(&self) -> f32 {
        self.ln_depth_prior
    }

    /// `MLP(sine(b))`, the positional query of reference boxes `[B, N, 4]`.
    fn query_pos(&self, reference: Tensor<3>) -> Tensor<3> {
        self.ref_point_head
            .forward(sine_embedding_boxes(reference, self.d_model))
    }

    /// The heads on `LN(tgt)`, and the next layer's state: `b'_l = σ(Δb_l + σ⁻¹(b_{l-1}))`
    /// (undetached) and `ln z_l`. `camera` is `[B, 1, 4]` intrinsics; with `depth_per_layer`,
    /// `depth` is read under the layer's own 2D box.
    fn predict(
        &self,
        part: &Part,
        camera: &Tensor<3>,
        depth: Option<&DepthMap>,
    ) -> (HeadOutput, Step) {
        let hs = self.norm.forward(part.tgt.clone());
        let delta = self.box_head.forward(hs.clone());
        let boxes = sigmoid(delta.clone() + inverse_sigmoid(part.reference_undetached.clone()));
        let next = sigmoid(delta + inverse_sigmoid(part.reference.clone()));
        let raw3 = self.box3d_head.forward(hs.clone());
        let (boxes3d, ln_depth) = if self.center3d_from_reference {
            let col = |t: &Tensor<3>, i: usize, n: usize| t.clone().narrow(2, i, n);
            let anchor = boxes.clone().detach();
            let centre = col(&anchor, 0, 2) + col(&anchor, 2, 2) * col(&raw3, 0, 2);
            let direction = (centre - col(camera, 2, 2)) / col(camera, 0, 2);
            let base = match depth.filter(|_| self.depth_per_layer) {
                Some(map) => map.at(anchor.clone()),
                None => part.ln_depth.clone(),
            };
            let ln_depth = base + col(&raw3, 2, 1);
            let rest = col(&raw3, 3, BOX3_ENCODED - 3);
            let encoded = Tensor::cat(vec![direction, ln_depth.clone(), rest], 2);
            (encoded, ln_depth.detach())
        } else {
            (raw3, part.ln_depth.clone())
        };
        let out = HeadOutput {
            logits: self.class_head.forward(hs),
            boxes,
            boxes3d: Some(boxes3d),
        };
        (
            out,
            Step {
                boxes: next,
                ln_depth,
            },
        )
    }
}

#[cfg(test)]
impl Decoder {
    /// The bias of the shared box head's last layer (tests of look forward twice).
    pub(crate) fn box_head_last_bias(&self) -> Tensor<1> {
        self.box_head.last_bias()
    }

    /// The decoder with its 3D head answering `output` for every query (last layer at zero
    /// weight and that bias).
    pub(crate) fn with_box3d_head_output(mut self, output: [f32; BOX3_ENCODED]) -> Self {
        self.box3d_head = self.box3d_head.with_constant_output(&output);
        self
    }
}

/// What a layer hands the next: `b'_l` (undetached) and `ln z_l` (detached).
struct Step {
    boxes: Tensor<3>,
    ln_depth: Tensor<3>,
}

impl Part {
    /// The next layer reads `b_l = detach(b'_l)`; its prediction uses `b'_l` itself.
    fn advance(&mut self, next: Step) {
        self.reference = next.boxes.clone().detach();
        self.reference_undetached = next.boxes;
        self.ln_depth = next.ln_depth;
    }
}
