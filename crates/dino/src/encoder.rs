//! The deformable transformer encoder (Deformable DETR, Zhu et al. 2021) and its
//! multi-scale deformable attention module, also used by the decoder's cross-attention.
//!
//! Every token `q` of the flattened multi-scale memory (`S = Σ_l H_l·W_l` tokens) attends to
//! `M` heads × `L` levels × `P` points around its reference point `p_q` (its pixel centre,
//! normalized):
//!
//! `MSDA(z_q, p_q, x) = W_o Σ_m Σ_l Σ_p A_mlqp · W_v x_l(p_q + Δp_mlqp / (W_l, H_l))`
//!
//! with `Δp = Linear(z_q)`, `A = softmax_{l,p}(Linear(z_q))`, `z_q = x_q + pos_q`. A layer is
//! post-norm: `x = LN(x + MSDA(x + pos, p, x))`, `x = LN(x + FFN(x))`, FFN = Linear, ReLU,
//! Linear. No dropout: the head is deterministic.

use std::f32::consts::TAU;

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::linear;

use crate::deform_attn::{LevelShapes, ms_deform_attn_softmax};

/// Configuration of an [`MsDeformAttn`] module.
#[derive(Config, Debug)]
pub struct MsDeformAttnConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Attention heads `M` (must divide `d`).
    pub num_heads: usize,
    /// Feature levels `L`.
    pub num_levels: usize,
    /// Sampling points per head and level `P`.
    pub num_points: usize,
}

impl MsDeformAttnConfig {
    /// Builds the module with Deformable DETR's initialization: zero offset weights with the
    /// radial bias (head `m` looks along direction `2πm/M`, point `p` at distance `p + 1`),
    /// zero attention weights (uniform attention), Xavier value/output projections.
    pub fn init(&self, device: &Device) -> MsDeformAttn {
        let (d, m, l, p) = (
            self.d_model,
            self.num_heads,
            self.num_levels,
            self.num_points,
        );
        let mut sampling_offsets = LinearConfig::new(d, m * l * p * 2).init(device);
        sampling_offsets.weight = Param::from_tensor(Tensor::zeros([d, m * l * p * 2], device));
        let mut bias = Vec::with_capacity(m * l * p * 2);
        for head in 0..m {
            let theta = head as f32 * TAU / m as f32;
            let (x, y) = (theta.cos(), theta.sin());
            let norm = x.abs().max(y.abs());
            for _ in 0..l {
                for point in 0..p {
                    let scale = (point + 1) as f32 / norm;
                    bias.push(x * scale);
                    bias.push(y * scale);
                }
            }
        }
        sampling_offsets.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(bias, [m * l * p * 2]),
            device,
        )));
        let mut attention_weights = LinearConfig::new(d, m * l * p).init(device);
        attention_weights.weight = Param::from_tensor(Tensor::zeros([d, m * l * p], device));
        attention_weights.bias = Some(Param::from_tensor(Tensor::zeros([m * l * p], device)));
        let xavier = |d_in, d_out| {
            let mut linear = LinearConfig::new(d_in, d_out)
                .with_initializer(burn::nn::Initializer::XavierUniform { gain: 1.0 })
                .init(device);
            linear.bias = Some(Param::from_tensor(Tensor::zeros([d_out], device)));
            linear
        };
        MsDeformAttn {
            sampling_offsets,
            attention_weights,
            value_proj: xavier(d, d),
            output_proj: xavier(d, d),
            num_heads: m,
            num_levels: l,
            num_points: p,
        }
    }
}

/// Where the queries of an [`MsDeformAttn`] look.
#[derive(Debug, Clone)]
pub enum Reference {
    /// `[B, Q, 2]` points `(x, y)` in `0..1`; offsets are in pixels of each level:
    /// `loc = p + Δp / (W_l, H_l)` (the encoder).
    Points(Tensor<3>),
    /// `[B, Q, 4]` boxes `(cx, cy, w, h)` in `0..1`; offsets are relative to the box:
    /// `loc = c + Δp / P · wh / 2` (the decoder).
    Boxes(Tensor<3>),
}

/// Multi-scale deformable attention, see the [module docs](self).
#[derive(Module, Debug)]
pub struct MsDeformAttn {
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
    num_heads: usize,
    num_levels: usize,
    num_points: usize,
}

impl MsDeformAttn {
    /// `query [B, Q, d]` attends to `input [B, S, d]` (the flattened levels `shapes`) around
    /// `reference`; returns `[B, Q, d]`.
    pub fn forward(
        &self,
        query: Tensor<3>,
        reference: Reference,
        input: Tensor<3>,
        shapes: &LevelShapes,
    ) -> Tensor<3> {
        let [b, q, d] = query.dims();
        let [_, s, _] = input.dims();
        let (m, l, p) = (self.num_heads, self.num_levels, self.num_points);
        assert_eq!(
            shapes.num_levels(),
            l,
            "deformable attention: built for {l} levels, given {}",
            shapes.num_levels()
        );
        let value = self.value_proj.forward(input).reshape([b, s, m, d / m]);
        // Logits: the softmax over each head's `L·P` samples runs inside the attention op.
        let logits = self
            .attention_weights
            .forward(query.clone())
            .reshape([b, q, m, l, p]);
        let locations = match reference {
            Reference::Points(points) => self.point_locations(query, points, shapes),
            Reference::Boxes(boxes) => {
                let offsets = self
                    .sampling_offsets
                    .forward(query)
                    .reshape([b, q, m, l, p, 2]);
                let centre = boxes
                    .clone()
                    .slice([0..b, 0..q, 0..2])
                    .reshape([b, q, 1, 1, 1, 2]);
                let half_wh = boxes
                    .slice([0..b, 0..q, 2..4])
                    .mul_scalar(0.5 / p as f32)
                    .reshape([b, q, 1, 1, 1, 2]);
                centre + offsets * half_wh
            }
        };
        let out = ms_deform_attn_softmax(value, shapes, locations, logits);
        self.output_proj.forward(out)
    }

    /// `[B, Q, M, L, P, 2]` sampling locations `p + Δp / (W_l, H_l)` of `query [B, Q, d]` around
    /// `points [B, Q, 2]`, as one matrix product: the normalizer is folded into the columns of
    /// the offsets' weight and bias, and the points enter as two more input columns whose
    /// weights copy them to every (head, level, point). Written as broadcasts, the division and
    /// the sum ran over pairs of elements (Flex's loops over the innermost contiguous run), a
    /// fifth of the head's inference on the main thread.
    fn point_locations(
        &self,
        query: Tensor<3>,
        points: Tensor<3>,
        shapes: &LevelShapes,
    ) -> Tensor<6> {
        let [b, q, _] = query.dims();
        let (m, l, p) = (self.num_heads, self.num_levels, self.num_points);
        let n = m * l * p * 2;
        let device = query.device();
        // Column `(head, level, point, c)` of the offsets is divided by level `l`'s width
        // (c = 0) or height (c = 1).
        let inverse: Vec<f32> = (0..m)
            .flat_map(|_| shapes.shapes().iter())
            .flat_map(|&[h, w]| (0..p).flat_map(move |_| [1.0 / w as f32, 1.0 / h as f32]))
            .collect();
        let inverse = Tensor::<1>::from_data(TensorData::new(inverse, [n]), &device);
        let copy_points: Vec<f32> = (0..2)
            .flat_map(|c| (0..n).map(move |j| if j % 2 == c { 1.0 } else { 0.0 }))
            .collect();
        let weight = Tensor::cat(
            vec![
                self.sampling_offsets.weight.val() * inverse.clone().reshape([1, n]),
                Tensor::from_data(TensorData::new(copy_points, [2, n]), &device),
            ],
            0,
        );
        let bias = self
            .sampling_offsets
            .bias
            .as_ref()
            .map(|bias| bias.val() * inverse);
        linear(Tensor::cat(vec![query, points], 2), weight, bias).reshape([b, q, m, l, p, 2])
    }
}

/// Configuration of the [`Encoder`].
#[derive(Config, Debug)]
pub struct EncoderConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Attention heads `M`.
    pub num_heads: usize,
    /// Feature levels `L`.
    pub num_levels: usize,
    /// Sampling points `P`.
    pub num_points: usize,
    /// Hidden width of the feed-forward network.
    pub ffn_dim: usize,
    /// Number of layers.
    pub num_layers: usize,
}

impl EncoderConfig {
    /// Builds the encoder on `device`.
    pub fn init(&self, device: &Device) -> Encoder {
        let layer = || EncoderLayer {
            self_attn: MsDeformAttnConfig::new(
                self.d_model,
                self.num_heads,
                self.num_levels,
                self.num_points,
            )
            .init(device),
            norm1: LayerNormConfig::new(self.d_model).init(device),
            ffn: Ffn::new(self.d_model, self.ffn_dim, device),
            norm2: LayerNormConfig::new(self.d_model).init(device),
        };
        Encoder {
            layers: (0..self.num_layers).map(|_| layer()).collect(),
        }
    }
}

/// The feed-forward block `Linear(d, d_ffn), ReLU, Linear(d_ffn, d)`.
#[derive(Module, Debug)]
pub struct Ffn {
    linear1: Linear,
    linear2: Linear,
}

impl Ffn {
    /// A block of width `d` and hidden width `d_ffn`.
    pub fn new(d: usize, d_ffn: usize, device: &Device) -> Self {
        Self {
            linear1: LinearConfig::new(d, d_ffn).init(device),
            linear2: LinearConfig::new(d_ffn, d).init(device),
        }
    }

    /// `[…, d] → […, d]`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.linear2.forward(relu(self.linear1.forward(x)))
    }
}

/// One post-norm encoder layer, see the [module docs](self).
#[derive(Module, Debug)]
pub struct EncoderLayer {
    self_attn: MsDeformAttn,
    norm1: LayerNorm,
    ffn: Ffn,
    norm2: LayerNorm,
}

impl EncoderLayer {
    /// `x, pos: [B, S, d]`, `reference: [B, S, 2]` → `[B, S, d]`.
    pub fn forward(
        &self,
        x: Tensor<3>,
        pos: Tensor<3>,
        reference: Tensor<3>,
        shapes: &LevelShapes,
    ) -> Tensor<3> {
        let attn = self.self_attn.forward(
            x.clone() + pos,
            Reference::Points(reference),
            x.clone(),
            shapes,
        );
        post_norm_ffn(&self.norm1, &self.ffn, &self.norm2, x, attn)
    }
}

/// The post-norm residual tail of an attention layer: `x = norm_a(x + attn)`, then
/// `norm_b(x + ffn(x))` (shared by the encoder's and the decoder's layers).
pub(crate) fn post_norm_ffn(
    norm_a: &LayerNorm,
    ffn: &Ffn,
    norm_b: &LayerNorm,
    x: Tensor<3>,
    attn: Tensor<3>,
) -> Tensor<3> {
    let x = norm_a.forward(x + attn);
    let f = ffn.forward(x.clone());
    norm_b.forward(x + f)
}

/// The encoder: a stack of [`EncoderLayer`]s over the flattened multi-scale memory.
#[derive(Module, Debug)]
pub struct Encoder {
    layers: Vec<EncoderLayer>,
}

impl Encoder {
    /// `src, pos: [B, S, d]` (tokens of `shapes`, level-major, row-major) → memory `[B, S, d]`.
    pub fn forward(&self, src: Tensor<3>, pos: Tensor<3>, shapes: &LevelShapes) -> Tensor<3> {
        let [b, s, _] = src.dims();
        let reference = token_centres(shapes, &src.device())
            .unsqueeze_dim::<3>(0)
            .expand([b, s, 2]);
        self.layers.iter().fold(src, |x, layer| {
            layer.forward(x, pos.clone(), reference.clone(), shapes)
        })
    }
}

/// `[S, 2]` normalized pixel centres `((x + ½)/W_l, (y + ½)/H_l)` of every token of `shapes`
/// (the encoder's reference points; no padding, so the same on every level).
pub fn token_centres(shapes: &LevelShapes, device: &Device) -> Tensor<2> {
    let mut values = Vec::with_capacity(shapes.num_tokens() * 2);
    for &[h, w] in shapes.shapes() {
        for y in 0..h {
            for x in 0..w {
                values.push((x as f32 + 0.5) / w as f32);
                values.push((y as f32 + 0.5) / h as f32);
            }
        }
    }
    Tensor::from_data(TensorData::new(values, [shapes.num_tokens(), 2]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deform_attn::ms_deform_attn_composed;
    use stalefusion_testkit::{assert_close, assert_close_nonzero, uniform};

    #[test]
    fn encoder_keeps_the_token_shape() {
        let device = Device::flex();
        let shapes = LevelShapes::new(vec![[4, 6], [2, 3]]);
        let s = shapes.num_tokens();
        let enc = EncoderConfig::new(16, 4, 2, 2, 32, 2).init(&device);
        let out = enc.forward(
            uniform([2, s, 16], -1.0, 1.0, 1, &device),
            uniform([2, s, 16], -1.0, 1.0, 2, &device),
            &shapes,
        );
        assert_eq!(out.dims(), [2, s, 16]);
    }

    /// At initialization (zero offset weights) a point query samples at `p + bias / (W, H)`:
    /// check against the composed op fed with those locations by hand.
    #[test]
    fn point_reference_offsets_are_in_level_pixels() {
        let device = Device::flex();
        let shapes = LevelShapes::new(vec![[4, 8]]);
        let attn = MsDeformAttnConfig::new(8, 2, 1, 1).init(&device);
        let query = uniform([1, 1, 8], -1.0, 1.0, 3, &device);
        let input = uniform([1, 32, 8], -1.0, 1.0, 4, &device);
        let point = Tensor::<3>::from_data(TensorData::new(vec![0.3f32, 0.6], [1, 1, 2]), &device);
        let got = attn.forward(query, Reference::Points(point), input.clone(), &shapes);
        // Head 0 looks along +x by 1 pixel, head 1 along -x (θ = π).
        let loc = vec![0.3 + 1.0 / 8.0, 0.6, 0.3 - 1.0 / 8.0, 0.6];
        let loc = Tensor::<6>::from_data(TensorData::new(loc, [1, 1, 2, 1, 1, 2]), &device);
        let value = attn.value_proj.forward(input).reshape([1, 32, 2, 4]);
        let weights = Tensor::<5>::ones([1, 1, 2, 1, 1], &device);
        let want = attn
            .output_proj
            .forward(ms_deform_attn_composed(value, &shapes, loc, weights));
        let diff = (got - want).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-5, "{diff}");
    }

    /// The one-product locations equal `p + (x·W + b) / (W_l, H_l)` written with broadcasts,
    /// in value and in the gradients of the query, the points, the weight and the bias: random
    /// weights, two levels of different widths and heights, two points, two images.
    #[test]
    fn point_locations_match_the_broadcast_formula() {
        // Relative to the largest reference value (1.8 for the locations, up to 3.2 for the
        // gradients here): within 1e-5 and 1e-4 absolute.
        const VALUE_TOL: f32 = 5e-6;
        const GRAD_TOL: f32 = 3e-5;
        let device = Device::flex().autodiff();
        let shapes = LevelShapes::new(vec![[4, 6], [3, 5]]);
        let (b, q, d, m, l, p) = (2, 3, 8, 2, 2, 2);
        let mut attn = MsDeformAttnConfig::new(d, m, l, p).init(&device);
        let n = m * l * p * 2;
        attn.sampling_offsets.weight =
            Param::from_tensor(uniform([d, n], -2.0, 2.0, 5, &device).require_grad());
        let query = uniform([b, q, d], -1.0, 1.0, 6, &device).require_grad();
        let points = uniform([b, q, 2], 0.0, 1.0, 7, &device).require_grad();
        let got = attn.point_locations(query.clone(), points.clone(), &shapes);
        let normalizer =
            Tensor::<1>::from_data(TensorData::new(vec![6.0f32, 4.0, 5.0, 3.0], [4]), &device)
                .reshape([1, 1, 1, l, 1, 2]);
        let offsets = attn
            .sampling_offsets
            .forward(query.clone())
            .reshape([b, q, m, l, p, 2]);
        let want = points.clone().reshape([b, q, 1, 1, 1, 2]) + offsets / normalizer;
        assert_close("values", got.to_data(), want.to_data(), VALUE_TOL);
        // A loss that weighs every location differently, so that no gradient cancels out.
        let weights = uniform([b, q, m, l, p, 2], -1.0, 1.0, 8, &device);
        let grads_got = (got * weights.clone()).sum().backward();
        let grads_want = (want * weights).sum().backward();
        let weight = attn.sampling_offsets.weight.val();
        let bias = attn
            .sampling_offsets
            .bias
            .as_ref()
            .expect("the offsets have a bias")
            .val();
        let grads = |grads: &_| {
            [
                ("query", query.grad(grads).map(|g| g.to_data())),
                ("points", points.grad(grads).map(|g| g.to_data())),
                ("weight", weight.grad(grads).map(|g| g.to_data())),
                ("bias", bias.grad(grads).map(|g| g.to_data())),
            ]
        };
        for ((what, got), (_, want)) in grads(&grads_got).into_iter().zip(grads(&grads_want)) {
            let (got, want) = (got.expect(what), want.expect(what));
            assert_close_nonzero(what, got, want, GRAD_TOL);
        }
    }
}
