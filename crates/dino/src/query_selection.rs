//! Mixed query selection (DINO §3.3, on Deformable DETR's two-stage proposals).
//!
//! Every encoder token proposes an anchor `a = (c_token, w = h = 0.05·2^l)` (level `l`),
//! kept in inverse-sigmoid space; tokens whose anchor leaves `0.01..0.99` are invalid (their
//! memory is zeroed and they are never selected while valid ones remain). The memory is
//! re-embedded, `m' = LN(Linear(m))`, scored by the encoder class head and refined by the
//! encoder box head, `b = σ(MLP(m') + σ⁻¹(a))`. The top `K` tokens by their largest class
//! logit give the decoder's **positional** queries: their boxes, detached, become the
//! reference boxes. The **content** queries stay learnable (`Embedding(K, d)`), DINO's
//! "mixed" choice: static content, dynamic anchors.

use burn::module::Param;
use burn::nn::{Embedding, EmbeddingConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

use crate::deform_attn::LevelShapes;
use crate::mlp::{Mlp, MlpConfig};
use crate::output::HeadOutput;
use crate::position::inverse_sigmoid_f32;

/// Width and height of a level-0 anchor proposal; level `l` doubles it `l` times.
pub const PROPOSAL_SIZE: f32 = 0.05;

/// Valid proposals lie strictly inside `PROPOSAL_VALID..1 - PROPOSAL_VALID` in every
/// coordinate.
pub const PROPOSAL_VALID: f32 = 0.01;

/// The prior probability `π` of the class heads' bias `−ln((1 − π)/π)` (focal loss init).
pub const PRIOR_PROB: f32 = 0.01;

/// A `Linear(d, K)` class head with its bias at the focal prior `−ln((1 − π)/π)`.
pub fn class_head(d: usize, num_classes: usize, device: &Device) -> Linear {
    let mut linear = LinearConfig::new(d, num_classes).init(device);
    let bias = -((1.0 - PRIOR_PROB) / PRIOR_PROB).ln();
    linear.bias = Some(Param::from_tensor(Tensor::full(
        [num_classes],
        bias,
        device,
    )));
    linear
}

/// Configuration of the [`QuerySelection`].
#[derive(Config, Debug)]
pub struct QuerySelectionConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Object classes `K_c`.
    pub num_classes: usize,
    /// Selected queries `K` (clamped to the token count at run time).
    pub num_queries: usize,
}

impl QuerySelectionConfig {
    /// Builds the selection on `device`.
    pub fn init(&self, device: &Device) -> QuerySelection {
        let d = self.d_model;
        QuerySelection {
            enc_output: LinearConfig::new(d, d).init(device),
            enc_output_norm: LayerNormConfig::new(d).init(device),
            enc_class: class_head(d, self.num_classes, device),
            // DINO copies the (zero-last) decoder box head: the first proposals are the anchors.
            enc_box: MlpConfig::new(d, d, 4, 3).with_zero_last(true).init(device),
            content: EmbeddingConfig::new(self.num_queries, d).init(device),
            num_queries: self.num_queries,
        }
    }
}

/// What the selection hands to the decoder and to the encoder's auxiliary loss.
#[derive(Debug, Clone)]
pub struct Selection {
    /// `[B, K, d]` learnable content queries.
    pub content: Tensor<3>,
    /// `[B, K, 4]` reference boxes in inverse-sigmoid space, **detached**.
    pub reference_unsig: Tensor<3>,
    /// The top-K proposals' logits and sigmoid boxes (not detached).
    pub encoder: HeadOutput,
}

/// Mixed query selection, see the [module docs](self).
#[derive(Module, Debug)]
pub struct QuerySelection {
    enc_output: Linear,
    enc_output_norm: LayerNorm,
    enc_class: Linear,
    enc_box: Mlp,
    content: Embedding,
    num_queries: usize,
}

impl QuerySelection {
    /// Selects `K = min(num_queries, S)` queries from the encoder memory `[B, S, d]`.
    pub fn forward(&self, memory: Tensor<3>, shapes: &LevelShapes) -> Selection {
        let [b, s, d] = memory.dims();
        let device = memory.device();
        let (proposals, valid) = proposals(shapes);
        let k = self.num_queries.min(s);
        let proposals = Tensor::<2>::from_data(TensorData::new(proposals, [s, 4]), &device)
            .unsqueeze_dim::<3>(0)
            .expand([b, s, 4]);
        let invalid = Tensor::<2, Bool>::from_data(
            TensorData::new(valid.iter().map(|v| !v).collect::<Vec<_>>(), [1, s]),
            &device,
        );
        let memory = memory.mask_fill(invalid.clone().unsqueeze_dim::<3>(2).expand([b, s, d]), 0.0);
        let memory = self
            .enc_output_norm
            .forward(self.enc_output.forward(memory));
        let logits = self.enc_class.forward(memory.clone());
        let boxes_unsig = self.enc_box.forward(memory) + proposals;

        // Rank by the largest class logit; invalid tokens go last.
        let [_, _, num_classes] = logits.dims();
        let score = logits
            .clone()
            .detach()
            .max_dim(2)
            .reshape([b, s])
            .mask_fill(invalid.expand([b, s]), -1e9);
        let (_, index) = score.topk_with_indices(k, 1);
        let logits = logits.gather(
            1,
            index
                .clone()
                .unsqueeze_dim::<3>(2)
                .expand([b, k, num_classes]),
        );
        let boxes_unsig = boxes_unsig.gather(1, index.unsqueeze_dim::<3>(2).expand([b, k, 4]));
        let content = self
            .content
            .weight
            .val()
            .slice([0..k, 0..d])
            .unsqueeze_dim::<3>(0)
            .expand([b, k, d]);
        Selection {
            content,
            reference_unsig: boxes_unsig.clone().detach(),
            encoder: HeadOutput {
                logits,
                boxes: sigmoid(boxes_unsig),
                boxes3d: None,
            },
        }
    }
}

/// The anchor of every token in inverse-sigmoid space (`[S·4]`, `(cx, cy, w, h)`) and whether
/// it is valid (every coordinate in `0.01..0.99`). Invalid anchors are set to `0` (the box
/// `(½, ½, ½, ½)`), finite where DINO puts `inf`, so no NaN can reach a gradient.
pub fn proposals(shapes: &LevelShapes) -> (Vec<f32>, Vec<bool>) {
    let mut values = Vec::with_capacity(shapes.num_tokens() * 4);
    let mut valid = Vec::with_capacity(shapes.num_tokens());
    for (level, &[h, w]) in shapes.shapes().iter().enumerate() {
        let size = PROPOSAL_SIZE * 2f32.powi(level as i32);
        for y in 0..h {
            for x in 0..w {
                let anchor = [
                    (x as f32 + 0.5) / w as f32,
                    (y as f32 + 0.5) / h as f32,
                    size,
                    size,
                ];
                let ok = anchor
                    .iter()
                    .all(|&a| a > PROPOSAL_VALID && a < 1.0 - PROPOSAL_VALID);
                valid.push(ok);
                values.extend(anchor.map(|a| if ok { inverse_sigmoid_f32(a) } else { 0.0 }));
            }
        }
    }
    (values, valid)
}

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_testkit::uniform;

    #[test]
    fn proposals_grow_with_the_level_and_mask_the_border() {
        // A 1x1 map at level 5 has w = 1.6: invalid.
        let shapes = LevelShapes::new(vec![[2, 4], [1, 2], [1, 1], [1, 1], [1, 1], [1, 1]]);
        let (p, valid) = proposals(&shapes);
        let sig = |u: f32| 1.0 / (1.0 + (-u).exp());
        assert!((sig(p[0]) - 0.125).abs() < 1e-6 && (sig(p[2]) - 0.05).abs() < 1e-6);
        // Level 1 token 0: w = 0.1.
        assert!((sig(p[8 * 4 + 2]) - 0.1).abs() < 1e-6);
        assert_eq!(valid[..12], [true; 12]);
        // Level 4: 0.8 (valid), level 5: 1.6 (invalid, set to 0).
        assert!(valid[12]);
        assert!(!valid[13]);
        assert_eq!(p[13 * 4..14 * 4], [0.0; 4]);
    }

    #[test]
    fn selects_top_k_by_the_largest_logit() {
        let device = Device::flex();
        let shapes = LevelShapes::new(vec![[2, 4], [1, 2]]);
        let sel = QuerySelectionConfig::new(8, 3, 5).init(&device);
        let memory = uniform([2, 10, 8], -1.0, 1.0, 7, &device);
        let out = sel.forward(memory.clone(), &shapes);
        assert_eq!(out.content.dims(), [2, 5, 8]);
        assert_eq!(out.reference_unsig.dims(), [2, 5, 4]);
        assert_eq!(out.encoder.logits.dims(), [2, 5, 3]);
        assert_eq!(out.encoder.boxes.dims(), [2, 5, 4]);
        // The selected scores are the 5 largest of all tokens, in decreasing order.
        let all = sel
            .enc_class
            .forward(sel.enc_output_norm.forward(sel.enc_output.forward(memory)))
            .max_dim(2)
            .reshape([2, 10])
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let got = out
            .encoder
            .logits
            .max_dim(2)
            .reshape([2, 5])
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for b in 0..2 {
            let mut want = all[b * 10..(b + 1) * 10].to_vec();
            want.sort_by(|x, y| y.total_cmp(x));
            assert_eq!(got[b * 5..(b + 1) * 5], want[..5]);
        }
        // K clamps to the token count.
        let big = QuerySelectionConfig::new(8, 3, 50).init(&device);
        let out = big.forward(uniform([1, 10, 8], -1.0, 1.0, 8, &device), &shapes);
        assert_eq!(out.content.dims(), [1, 10, 8]);
    }
}
