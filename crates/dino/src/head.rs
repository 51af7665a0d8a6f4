//! The DINO head (Zhang et al. 2022, on Deformable DETR): multi-scale feature maps in,
//! class / 2D box / 3D box predictions of every decoder layer, the encoder proposals and the
//! denoising queries out.
//!
//! `levels → input projection (+ extra levels) → + pos → encoder → mixed query selection →
//! [denoising queries ‖ matching queries] → decoder → heads`.
//!
//! - Input projection: per input level `GN(Conv1x1(x))`; each extra level
//!   `GN(Conv3x3/2(·))` of the last input (first extra) or the previous extra level.
//! - Positional embedding: the normalized pixel sine embedding with DINO's temperature 20
//!   ([`crate::position::PIXEL_TEMPERATURE`]) plus a learnable embedding per level.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Initializer, PaddingConfig2d};
use burn::prelude::*;
use stalefusion_kernels::conv::conv2d;
use thiserror::Error;

use crate::decoder::{Center3d, Decoder, DecoderConfig, DecoderQueries};
use crate::deform_attn::LevelShapes;
use crate::denoising::{Denoising, DenoisingConfig, attention_mask};
use crate::depth::DepthMap;
use crate::encoder::{Encoder, EncoderConfig};
use crate::output::{DinoOutput, DnOutput, ImageTargets};
use crate::position::{PIXEL_TEMPERATURE, sine_embedding_2d};
use crate::query_selection::{QuerySelection, QuerySelectionConfig};

/// Why a [`DinoHeadConfig`] cannot build a head.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DinoConfigError {
    /// A size that must be positive is zero.
    #[error("dino: `{name}` must be > 0")]
    Zero {
        /// The config field.
        name: &'static str,
    },
    /// `num_heads` does not divide `d_model`.
    #[error("dino: num_heads = {num_heads} does not divide d_model = {d_model}")]
    HeadsDoNotDivide {
        /// Model width.
        d_model: usize,
        /// Attention heads.
        num_heads: usize,
    },
    /// `norm_groups` does not divide `d_model`.
    #[error("dino: norm_groups = {norm_groups} does not divide d_model = {d_model}")]
    GroupsDoNotDivide {
        /// Model width.
        d_model: usize,
        /// GroupNorm groups.
        norm_groups: usize,
    },
    /// The sine embeddings split `d_model` into 4 sin/cos halves.
    #[error("dino: d_model = {0} must be a multiple of 4 (sine embeddings)")]
    DModelNotMultipleOf4(usize),
    /// Fewer levels than input levels.
    #[error("dino: num_levels = {num_levels} < num_input_levels = {num_input_levels}")]
    TooFewLevels {
        /// Levels of the transformer.
        num_levels: usize,
        /// Input levels.
        num_input_levels: usize,
    },
    /// The depth prior is not a finite positive distance.
    #[error("dino: depth_prior_m = {0} must be a finite positive distance in metres")]
    DepthPrior(f32),
    /// A noise parameter is negative or not finite, or the label noise ratio exceeds 1.
    #[error("dino: `{name}` = {value} is out of range")]
    BadNoise {
        /// The config field.
        name: &'static str,
        /// The value given.
        value: f32,
    },
}

/// Configuration of a [`DinoHead`]; the defaults are the paper preset except `in_channels`.
#[derive(Config, Debug)]
pub struct DinoHeadConfig {
    /// Channels of every input level.
    pub in_channels: usize,
    /// Input levels (strides 8, 16, 32).
    #[config(default = 3)]
    pub num_input_levels: usize,
    /// Transformer levels `L` (`>= num_input_levels`; the rest are made by stride-2 convs).
    #[config(default = 4)]
    pub num_levels: usize,
    /// Model width `d`.
    #[config(default = 256)]
    pub d_model: usize,
    /// Attention heads `M`.
    #[config(default = 8)]
    pub num_heads: usize,
    /// Deformable sampling points per head and level `P`.
    #[config(default = 4)]
    pub num_points: usize,
    /// Encoder layers.
    #[config(default = 6)]
    pub enc_layers: usize,
    /// Decoder layers.
    #[config(default = 6)]
    pub dec_layers: usize,
    /// Hidden width of the feed-forward networks.
    #[config(default = 2048)]
    pub ffn_dim: usize,
    /// Matching queries `K` (clamped to the token count).
    #[config(default = 900)]
    pub num_queries: usize,
    /// Object classes `K_c` (Car, Cyc, Ped).
    #[config(default = 3)]
    pub num_classes: usize,
    /// Denoising query budget (`0` disables denoising).
    #[config(default = 100)]
    pub dn_number: usize,
    /// Label noise ratio (a label is resampled w.p. half of it).
    #[config(default = 0.5)]
    pub label_noise_ratio: f32,
    /// Box noise scale `λ`.
    #[config(default = 1.0)]
    pub box_noise_scale: f32,
    /// Groups of the input projections' GroupNorm (must divide `d_model`).
    #[config(default = 32)]
    pub norm_groups: usize,
    /// How the 3D head places a box's centre (configs saved before this field are read as
    /// [`Center3d::Absolute`] by the detector's config loader).
    #[config(default = "Center3d::Reference")]
    pub center3d: Center3d,
    /// Depth prior `z_0` of [`Center3d::Reference`], metres: by default about the geometric
    /// mean depth of the default simulated data's positive objects (`dataset stats`: 39 m).
    #[config(default = 40.0)]
    pub depth_prior_m: f32,
    /// With [`Center3d::Reference`]: start each query's depth at the nearest sensor point
    /// of the cell under its initial reference centre ([`DepthMap`], given to
    /// [`DinoHead::forward_with_depth`]) where there is one, else at `depth_prior_m`.
    #[config(default = true)]
    pub depth_from_points: bool,
    /// With `depth_from_points`: every decoder layer reads the depth map under its own
    /// predicted 2D box (see [`crate::decoder::DecoderConfig::depth_per_layer`]).
    #[config(default = false)]
    pub depth_per_layer: bool,
    /// With `depth_from_points`: the depth map also holds the nearest point of every half
    /// and quarter cell, and a box reads the coarsest cell no larger than half its shorter
    /// side ([`DepthMap`]; built by the caller, who asks [`DinoHead::depth_fine_cells`]).
    #[config(default = false)]
    pub depth_fine_cells: bool,
}

impl DinoHeadConfig {
    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), DinoConfigError> {
        for (name, value) in [
            ("in_channels", self.in_channels),
            ("num_input_levels", self.num_input_levels),
            ("d_model", self.d_model),
            ("num_heads", self.num_heads),
            ("num_points", self.num_points),
            ("dec_layers", self.dec_layers),
            ("ffn_dim", self.ffn_dim),
            ("num_queries", self.num_queries),
            ("num_classes", self.num_classes),
            ("norm_groups", self.norm_groups),
        ] {
            if value == 0 {
                return Err(DinoConfigError::Zero { name });
            }
        }
        if !self.d_model.is_multiple_of(self.num_heads) {
            return Err(DinoConfigError::HeadsDoNotDivide {
                d_model: self.d_model,
                num_heads: self.num_heads,
            });
        }
        if !self.d_model.is_multiple_of(self.norm_groups) {
            return Err(DinoConfigError::GroupsDoNotDivide {
                d_model: self.d_model,
                norm_groups: self.norm_groups,
            });
        }
        if !self.d_model.is_multiple_of(4) {
            return Err(DinoConfigError::DModelNotMultipleOf4(self.d_model));
        }
        if self.num_levels < self.num_input_levels {
            return Err(DinoConfigError::TooFewLevels {
                num_levels: self.num_levels,
                num_input_levels: self.num_input_levels,
            });
        }
        for (name, value, max) in [
            ("label_noise_ratio", self.label_noise_ratio, 1.0),
            ("box_noise_scale", self.box_noise_scale, f32::MAX),
        ] {
            if !(0.0..=max).contains(&value) {
                return Err(DinoConfigError::BadNoise { name, value });
            }
        }
        if !(self.depth_prior_m.is_finite() && self.depth_prior_m > 0.0) {
            return Err(DinoConfigError::DepthPrior(self.depth_prior_m));
        }
        Ok(())
    }

    /// Builds the head on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self, device: &Device) -> DinoHead {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        let d = self.d_model;
        let norm = || GroupNormConfig::new(self.norm_groups, d).init(device);
        let input_proj = (0..self.num_levels)
            .map(|l| {
                let conv = if l < self.num_input_levels {
                    Conv2dConfig::new([self.in_channels, d], [1, 1])
                } else {
                    let cin = if l == self.num_input_levels {
                        self.in_channels
                    } else {
                        d
                    };
                    Conv2dConfig::new([cin, d], [3, 3])
                        .with_stride([2, 2])
                        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                };
                Projection {
                    conv: conv
                        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
                        .init(device),
                    norm: norm(),
                }
            })
            .collect();
        DinoHead {
            input_proj,
            level_embed: Initializer::Normal {
                mean: 0.0,
                std: 1.0,
            }
            .init([self.num_levels, d], device),
            encoder: EncoderConfig::new(
                d,
                self.num_heads,
                self.num_levels,
                self.num_points,
                self.ffn_dim,
                self.enc_layers,
            )
            .init(device),
            selection: QuerySelectionConfig::new(d, self.num_classes, self.num_queries)
                .init(device),
            denoising: DenoisingConfig::new(
                d,
                self.num_classes,
                self.dn_number,
                self.label_noise_ratio,
                self.box_noise_scale,
            )
            .init(device),
            decoder: DecoderConfig::new(
                d,
                self.num_heads,
                self.num_levels,
                self.num_points,
                self.ffn_dim,
                self.dec_layers,
                self.num_classes,
            )
            .with_center3d(self.center3d)
            .with_depth_prior_m(self.depth_prior_m)
            .with_depth_per_layer(self.depth_per_layer)
            .init(device),
            num_input_levels: self.num_input_levels,
            d_model: d,
            depth_from_points: self.depth_from_points && self.center3d == Center3d::Reference,
            depth_fine_cells: self.depth_fine_cells,
        }
    }
}

/// A level's projection to `d` channels, `GN(conv(x))`.
#[derive(Module, Debug)]
pub struct Projection {
    conv: Conv2d,
    norm: GroupNorm,
}

/// The DINO head, see the [module docs](self).
#[derive(Module, Debug)]
pub struct DinoHead {
    input_proj: Vec<Projection>,
    /// `[L, d]` learnable level embedding added to the positional embedding.
    level_embed: Param<Tensor<2>>,
    encoder: Encoder,
    selection: QuerySelection,
    denoising: Denoising,
    decoder: Decoder,
    num_input_levels: usize,
    d_model: usize,
    depth_from_points: bool,
    depth_fine_cells: bool,
}

impl DinoHead {
    /// Predicts from `levels` (`num_input_levels` maps `[B, in_channels, H_l, W_l]`, finest
    /// first) seen by cameras with `intrinsics [B, 4]` (`fx/W, fy/H, cx/W, cy/H`). With
    /// `targets` (one per image) and denoising enabled, the denoising queries are built from
    /// them with noise drawn from `seed` (same seed, same output).
    ///
    /// # Panics
    /// If the number of levels or of targets does not fit.
    pub fn forward(
        &self,
        levels: Vec<Tensor<4>>,
        intrinsics: Tensor<2>,
        targets: Option<&[ImageTargets]>,
        seed: u64,
    ) -> DinoOutput {
        self.forward_with_depth(levels, intrinsics, None, targets, seed)
    }

    /// Whether the head reads a [`DepthMap`] (`depth_from_points` with
    /// [`Center3d::Reference`]); [`Self::forward_with_depth`] ignores one otherwise.
    pub fn uses_depth_map(&self) -> bool {
        self.depth_from_points
    }

    /// Whether the [`DepthMap`] given to [`Self::forward_with_depth`] should hold the half
    /// and quarter cells ([`DepthMap::with_fine_levels`]).
    pub fn depth_fine_cells(&self) -> bool {
        self.depth_fine_cells
    }

    /// `ln z_0` where a [`DepthMap`] has no point (`ln depth_prior_m`).
    pub fn ln_depth_prior(&self) -> f32 {
        self.decoder.ln_depth_prior()
    }

    /// [`Self::forward`] with the queries' depth started from `depth` (when the head
    /// [uses it](Self::uses_depth_map)).
    ///
    /// # Panics
    /// As [`Self::forward`].
    pub fn forward_with_depth(
        &self,
        levels: Vec<Tensor<4>>,
        intrinsics: Tensor<2>,
        depth: Option<&DepthMap>,
        targets: Option<&[ImageTargets]>,
        seed: u64,
    ) -> DinoOutput {
        let depth = depth.filter(|_| self.depth_from_points);
        assert_eq!(
            levels.len(),
            self.num_input_levels,
            "dino: expected {} input levels, got {}",
            self.num_input_levels,
            levels.len()
        );
        let batch = levels[0].dims()[0];
        let device = levels[0].device();
        let d = self.d_model;

        // Input projection and extra levels.
        let last = levels.last().cloned().expect("at least one level");
        let mut maps: Vec<Tensor<4>> = Vec::with_capacity(self.input_proj.len());
        for (l, proj) in self.input_proj.iter().enumerate() {
            let x = if l < self.num_input_levels {
                levels[l].clone()
            } else if l == self.num_input_levels {
                last.clone()
            } else {
                maps[l - 1].clone()
            };
            maps.push(proj.norm.forward(conv2d(&proj.conv, x)));
        }

        // Flatten to tokens, add the positional and level embeddings.
        let shapes = LevelShapes::new(
            maps.iter()
                .map(|m| {
                    let [_, _, h, w] = m.dims();
                    [h, w]
                })
                .collect::<Vec<_>>(),
        );
        let level_embed = self.level_embed.val();
        let mut src = Vec::with_capacity(maps.len());
        let mut pos = Vec::with_capacity(maps.len());
        for (l, map) in maps.into_iter().enumerate() {
            let [b, c, h, w] = map.dims();
            src.push(map.reshape([b, c, h * w]).swap_dims(1, 2));
            let p = sine_embedding_2d(h, w, d, PIXEL_TEMPERATURE, &device)
                + level_embed.clone().slice([l..l + 1, 0..d]);
            pos.push(p.unsqueeze_dim::<3>(0).expand([b, h * w, d]));
        }
        let memory = self
            .encoder
            .forward(Tensor::cat(src, 1), Tensor::cat(pos, 1), &shapes);

        let selection = self.selection.forward(memory.clone(), &shapes);
        let [_, num_matching, _] = selection.content.dims();
        let dn = targets.and_then(|targets| {
            assert_eq!(
                targets.len(),
                batch,
                "dino: {} targets for a batch of {batch}",
                targets.len()
            );
            self.denoising.forward(targets, seed, &device)
        });
        let dn = dn.map(|q| {
            let n = q.meta.num_queries();
            let t = n + num_matching;
            let mask = attention_mask(&q.meta, num_matching);
            let mask = Tensor::<2, Bool>::from_data(TensorData::new(mask, [t, t]), &device)
                .slice([0..n, 0..t])
                .unsqueeze_dim::<3>(0)
                .expand([batch, n, t]);
            let queries = DecoderQueries {
                content: q.content,
                reference_unsig: q.reference_unsig,
            };
            (queries, mask, q.meta)
        });
        let (dn_in, meta) = match dn {
            Some((q, mask, meta)) => (Some((q, mask)), Some(meta)),
            None => (None, None),
        };
        let out = self.decoder.forward(
            DecoderQueries {
                content: selection.content,
                reference_unsig: selection.reference_unsig,
            },
            dn_in,
            memory,
            &shapes,
            intrinsics,
            depth,
        );
        DinoOutput {
            layers: out.layers,
            encoder: selection.encoder,
            dn: match (out.dn_layers, meta) {
                (Some(layers), Some(meta)) => Some(DnOutput { layers, meta }),
                _ => None,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::{BOX3_ENCODED, DnMeta, HeadOutput};
    use burn::module::{ModuleMapper, Param};
    use stalefusion_testkit::{params_without_gradient, uniform};

    fn tiny() -> DinoHeadConfig {
        DinoHeadConfig::new(16)
            .with_num_levels(4)
            .with_d_model(32)
            .with_num_heads(4)
            .with_num_points(2)
            .with_enc_layers(1)
            .with_dec_layers(2)
            .with_ffn_dim(64)
            .with_num_queries(20)
            .with_dn_number(12)
            .with_norm_groups(8)
    }

    /// Intrinsics `fx/W, fy/H, cx/W, cy/H` of a 70° camera with a 2:1 image, per image.
    const CAMERA: [f32; 4] = [0.714_074, 1.428_148, 0.5, 0.5];

    fn camera(batch: usize, device: &Device) -> Tensor<2> {
        Tensor::<1>::from_floats(CAMERA, device)
            .unsqueeze_dim::<2>(0)
            .repeat_dim(0, batch)
    }

    fn levels(batch: usize, seed: u64, device: &Device) -> Vec<Tensor<4>> {
        vec![
            uniform([batch, 16, 8, 16], -1.0, 1.0, seed, device),
            uniform([batch, 16, 4, 8], -1.0, 1.0, seed + 1, device),
            uniform([batch, 16, 2, 4], -1.0, 1.0, seed + 2, device),
        ]
    }

    fn targets() -> Vec<ImageTargets> {
        vec![
            ImageTargets {
                labels: vec![0, 2],
                boxes: vec![[0.3, 0.4, 0.1, 0.2], [0.6, 0.5, 0.2, 0.1]],
                boxes3d: vec![[0.0; BOX3_ENCODED]; 2],
                ignore: vec![false, false],
            },
            ImageTargets {
                labels: vec![1, 0, 1],
                boxes: vec![
                    [0.5, 0.6, 0.08, 0.12],
                    [0.2, 0.2, 0.1, 0.1],
                    [0.7, 0.3, 0.1, 0.2],
                ],
                boxes3d: vec![[0.0; BOX3_ENCODED]; 3],
                ignore: vec![false, true, false],
            },
        ]
    }

    fn check_shapes(out: &HeadOutput, b: usize, q: usize, with_3d: bool) {
        assert_eq!(out.logits.dims(), [b, q, 3]);
        assert_eq!(out.boxes.dims(), [b, q, 4]);
        assert_eq!(
            out.boxes3d.as_ref().map(|t| t.dims()),
            with_3d.then_some([b, q, BOX3_ENCODED])
        );
    }

    #[test]
    fn validate_rejects_bad_configs() {
        assert_eq!(tiny().validate(), Ok(()));
        assert_eq!(DinoHeadConfig::new(256).validate(), Ok(()));
        assert!(matches!(
            tiny().with_num_heads(5).validate(),
            Err(DinoConfigError::HeadsDoNotDivide { .. })
        ));
        assert!(matches!(
            tiny().with_norm_groups(6).validate(),
            Err(DinoConfigError::GroupsDoNotDivide { .. })
        ));
        assert!(matches!(
            tiny().with_num_levels(2).validate(),
            Err(DinoConfigError::TooFewLevels { .. })
        ));
        assert!(matches!(
            tiny()
                .with_d_model(30)
                .with_num_heads(3)
                .with_norm_groups(3)
                .validate(),
            Err(DinoConfigError::DModelNotMultipleOf4(30))
        ));
        assert!(matches!(
            tiny().with_label_noise_ratio(1.5).validate(),
            Err(DinoConfigError::BadNoise { .. })
        ));
        assert_eq!(
            tiny().with_depth_prior_m(0.0).validate(),
            Err(DinoConfigError::DepthPrior(0.0))
        );
        assert_eq!(
            tiny().with_num_queries(0).validate(),
            Err(DinoConfigError::Zero {
                name: "num_queries"
            })
        );
    }

    /// With [`Center3d::Reference`] and the 3D head's last layer at zero weight and bias
    /// `o`, every layer's centre is the back-projection of its own 2D box centre moved by
    /// `wh ⊙ (o_0, o_1)`, and its log depth the prior plus `o_2` per layer so far.
    #[test]
    fn reference_centres_back_project_the_2d_box_and_refine_depth() {
        let device = Device::flex();
        let prior = 15.0f32;
        let mut head = tiny()
            .with_center3d(Center3d::Reference)
            .with_depth_prior_m(prior)
            .init(&device);
        let o = [0.1f32, -0.2, 0.3];
        let mut bias = [0.0f32; BOX3_ENCODED];
        bias[..3].copy_from_slice(&o);
        head.decoder = head.decoder.with_box3d_head_output(bias);
        let out = head.forward(levels(2, 1, &device), camera(2, &device), None, 0);
        let [fx, fy, cx, cy] = CAMERA;
        for (l, layer) in out.layers.iter().enumerate() {
            let boxes: Vec<f32> = layer.boxes.clone().into_data().try_to_vec().expect("f32");
            let b3 = layer.boxes3d.clone().expect("3d").into_data();
            let b3: Vec<f32> = b3.try_to_vec().expect("f32");
            for (q, b) in boxes.chunks(4).enumerate() {
                let e = &b3[q * BOX3_ENCODED..(q + 1) * BOX3_ENCODED];
                let u = b[0] + b[2] * o[0];
                let v = b[1] + b[3] * o[1];
                assert!(
                    (e[0] - (u - cx) / fx).abs() < 1e-5,
                    "layer {l} query {q}: x/z"
                );
                assert!(
                    (e[1] - (v - cy) / fy).abs() < 1e-5,
                    "layer {l} query {q}: y/z"
                );
                let ln_z = prior.ln() + o[2] * (l + 1) as f32;
                assert!(
                    (e[2] - ln_z).abs() < 1e-5,
                    "layer {l} query {q}: ln z {}",
                    e[2]
                );
                assert_eq!(e[3..], bias[3..]);
            }
        }
    }

    /// With `depth_per_layer`, every layer's log depth is the depth map under its own 2D box
    /// centre plus `o_2` (not accumulated over layers).
    #[test]
    fn per_layer_depth_reads_the_map_under_each_layers_box() {
        let device = Device::flex();
        let mut head = tiny()
            .with_center3d(Center3d::Reference)
            .with_depth_per_layer(true)
            .init(&device);
        let o2 = 0.25f32;
        let mut bias = [0.0f32; BOX3_ENCODED];
        bias[2] = o2;
        head.decoder = head.decoder.with_box3d_head_output(bias);
        // A 4 x 8 map whose cells all differ: 10 m + the cell's index, for both images.
        let (gh, gw) = (4, 8);
        let nearest: Vec<f32> = (0..2 * gh * gw)
            .map(|i| 10.0 + (i % (gh * gw)) as f32)
            .collect();
        let map = DepthMap::from_nearest(
            Tensor::from_data(TensorData::new(nearest, [2, gh * gw]), &device),
            (gh, gw),
            40f32.ln(),
        );
        let out = head.forward_with_depth(
            levels(2, 1, &device),
            camera(2, &device),
            Some(&map),
            None,
            0,
        );
        for (l, layer) in out.layers.iter().enumerate() {
            let boxes: Vec<f32> = layer.boxes.clone().into_data().try_to_vec().expect("f32");
            let b3 = layer.boxes3d.clone().expect("3d").into_data();
            let b3: Vec<f32> = b3.try_to_vec().expect("f32");
            for (q, b) in boxes.chunks(4).enumerate() {
                let row = ((b[1] * gh as f32).floor() as usize).min(gh - 1);
                let col = ((b[0] * gw as f32).floor() as usize).min(gw - 1);
                let want = (10.0 + (row * gw + col) as f32).ln() + o2;
                let got = b3[q * BOX3_ENCODED + 2];
                assert!(
                    (got - want).abs() < 1e-5,
                    "layer {l} query {q}: ln z {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn output_shapes_with_and_without_targets() {
        let device = Device::flex();
        let head = tiny().init(&device);
        let out = head.forward(levels(2, 1, &device), camera(2, &device), None, 0);
        assert_eq!(out.layers.len(), 2);
        for layer in &out.layers {
            check_shapes(layer, 2, 20, true);
        }
        check_shapes(&out.encoder, 2, 20, false);
        assert!(out.dn.is_none());

        let t = targets();
        let out = head.forward(levels(2, 1, &device), camera(2, &device), Some(&t), 0);
        let dn = out.dn.expect("denoising with targets");
        // max_gt = 2 (image 1 ignores one object), groups = 12 / 4 = 3.
        assert_eq!(
            dn.meta,
            DnMeta {
                groups: 3,
                max_gt: 2,
                num_gt: vec![2, 2]
            }
        );
        assert_eq!(dn.layers.len(), 2);
        for layer in &dn.layers {
            check_shapes(layer, 2, 12, true);
        }
        for layer in &out.layers {
            check_shapes(layer, 2, 20, true);
        }
        // Boxes are probabilities.
        let b = out.layers[1].boxes.clone();
        assert!(b.clone().min().into_scalar::<f32>() >= 0.0 && b.max().into_scalar::<f32>() <= 1.0);
        // Tokens: 8·16 + 4·8 + 2·4 + 1·2 = 170 >= 20 queries; few tokens clamp K.
        let small = tiny().with_num_queries(500).init(&device);
        let out = small.forward(levels(1, 1, &device), camera(1, &device), None, 0);
        check_shapes(&out.layers[0], 1, 170, true);
        // No denoising when disabled or when every object is ignored.
        let off = tiny().with_dn_number(0).init(&device);
        assert!(
            off.forward(levels(2, 1, &device), camera(2, &device), Some(&t), 0)
                .dn
                .is_none()
        );
        let ignored: Vec<ImageTargets> = t
            .iter()
            .map(|t| ImageTargets {
                ignore: vec![true; t.len()],
                ..t.clone()
            })
            .collect();
        assert!(
            head.forward(levels(2, 1, &device), camera(2, &device), Some(&ignored), 0)
                .dn
                .is_none()
        );
    }

    #[test]
    fn matching_outputs_do_not_see_the_denoising_queries() {
        let device = Device::flex();
        // Perturbed so that the attention is not near-uniform and queries differ.
        let head = perturbed(tiny().init(&device), 0.1, 3);
        let bits = |out: &DinoOutput| -> Vec<Vec<f32>> {
            out.layers
                .iter()
                .flat_map(|l| {
                    [
                        l.logits.to_data().try_to_vec::<f32>().unwrap(),
                        l.boxes.to_data().try_to_vec::<f32>().unwrap(),
                        l.boxes3d
                            .as_ref()
                            .unwrap()
                            .to_data()
                            .try_to_vec::<f32>()
                            .unwrap(),
                    ]
                })
                .collect()
        };
        let plain = head.forward(levels(2, 5, &device), camera(2, &device), None, 7);
        let t = targets();
        let with_dn = head.forward(levels(2, 5, &device), camera(2, &device), Some(&t), 7);
        let mut other = t.clone();
        other[0].boxes[0] = [0.7, 0.7, 0.3, 0.3];
        other[1].labels[0] = 2;
        let other_dn = head.forward(levels(2, 5, &device), camera(2, &device), Some(&other), 11);
        assert!(with_dn.dn.is_some() && other_dn.dn.is_some());
        assert_eq!(bits(&plain), bits(&with_dn));
        assert_eq!(bits(&plain), bits(&other_dn));
        // The denoising outputs do depend on the targets.
        let dn_boxes = |o: &DinoOutput| {
            o.dn.as_ref().unwrap().layers[1]
                .boxes
                .to_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        assert_ne!(dn_boxes(&with_dn), dn_boxes(&other_dn));
    }

    /// Group 0's noise is drawn first, so with budgets of 1 and 3 groups group 0 gets the
    /// same queries; the mask hides the other groups from it, so its outputs agree (up to
    /// the rounding of a softmax over more, exactly zero-weighted, keys).
    #[test]
    fn denoising_groups_do_not_see_each_other() {
        let device = Device::flex();
        let mut head = perturbed(tiny().init(&device), 0.1, 4);
        let t = targets();
        head.denoising.set_dn_number(4);
        let one = head
            .forward(levels(2, 5, &device), camera(2, &device), Some(&t), 3)
            .dn
            .unwrap();
        head.denoising.set_dn_number(12);
        let three = head
            .forward(levels(2, 5, &device), camera(2, &device), Some(&t), 3)
            .dn
            .unwrap();
        assert_eq!((one.meta.groups, three.meta.groups), (1, 3));
        for (a, b) in one.layers.iter().zip(&three.layers) {
            let gs = one.meta.group_size();
            let b0 = b.boxes.clone().slice([0..2, 0..gs, 0..4]);
            let l0 = b.logits.clone().slice([0..2, 0..gs, 0..3]);
            let db = (a.boxes.clone() - b0).abs().max().into_scalar::<f32>();
            let dl = (a.logits.clone() - l0).abs().max().into_scalar::<f32>();
            assert!(
                db < 1e-5 && dl < 1e-4,
                "group 0 changed with more groups: {db} {dl}"
            );
        }
        // Group 1 differs from group 0 (other noise), so the check above is not vacuous.
        let gs = three.meta.group_size();
        let last = &three.layers[1].boxes;
        let g0 = last.clone().slice([0..2, 0..gs, 0..4]);
        let g1 = last.clone().slice([0..2, gs..2 * gs, 0..4]);
        assert!((g0 - g1).abs().max().into_scalar::<f32>() > 1e-3);
    }

    /// At initialization exactly the paths described at
    /// [`every_parameter_gets_a_gradient`] are blocked (and nothing else).
    #[test]
    fn only_the_zero_initialized_paths_block_gradients_at_init() {
        let device = Device::flex().autodiff();
        let head = tiny().init(&device);
        let t = targets();
        let out = head.forward(levels(2, 3, &device), camera(2, &device), Some(&t), 1);
        let dn = out.dn.as_ref().unwrap();
        let mut loss = loss_of(&out.encoder);
        for layer in out.layers.iter().chain(&dn.layers) {
            loss = loss + loss_of(layer);
        }
        let grads = loss.backward();
        let (_, bad) = params_without_gradient(&head, &grads);
        let mut bad: Vec<String> = bad
            .iter()
            .map(|p| p.split(' ').next().unwrap().to_string())
            .collect();
        bad.sort();
        let mut want = vec!["level_embed".to_string()];
        for mlp in ["selection.enc_box", "decoder.box_head"] {
            for p in [
                "layers.0.weight",
                "layers.0.bias",
                "layers.1.weight",
                "layers.1.bias",
            ] {
                want.push(format!("{mlp}.{p}"));
            }
        }
        want.sort();
        assert_eq!(bad, want);
    }

    #[test]
    fn denoising_is_seeded() {
        let device = Device::flex();
        let head = tiny().init(&device);
        let t = targets();
        let run = |seed| {
            head.forward(levels(2, 1, &device), camera(2, &device), Some(&t), seed)
                .dn
                .unwrap()
                .layers[0]
                .boxes
                .to_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }

    /// Adds uniform noise in `±amplitude` to every parameter, so the zero-initialized layers
    /// (sampling offsets, attention weights, last box layers) no longer block gradient paths.
    fn perturbed(head: DinoHead, amplitude: f32, seed: u64) -> DinoHead {
        struct Perturb {
            amplitude: f32,
            seed: u64,
        }
        impl ModuleMapper for Perturb {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                self.seed += 1;
                let (amplitude, seed) = (self.amplitude, self.seed);
                param.map(|t| {
                    let noise = uniform(t.dims(), -amplitude, amplitude, seed, &t.device());
                    let require = t.is_require_grad();
                    let out = (t + noise).detach();
                    if require { out.require_grad() } else { out }
                })
            }
        }
        head.map(&mut Perturb { amplitude, seed })
    }

    fn loss_of(out: &HeadOutput) -> Tensor<1> {
        let mut loss = out.logits.clone().mean() + out.boxes.clone().powf_scalar(2.0).mean();
        if let Some(b3) = &out.boxes3d {
            loss = loss + b3.clone().mean();
        }
        loss
    }

    /// At initialization some paths are blocked by design (Deformable DETR's zero sampling
    /// offset and attention weight matrices stop the gradient reaching the queries through
    /// them, so the level embedding gets none; DINO's zero last box layer blocks the box
    /// MLPs' first layers). Structurally every parameter is reachable: after a perturbation
    /// (a trained state), all get a gradient from the encoder, decoder and denoising losses.
    #[test]
    fn every_parameter_gets_a_gradient() {
        let device = Device::flex().autodiff();
        let head = perturbed(tiny().init(&device), 0.05, 1);
        let t = targets();
        let out = head.forward(levels(2, 3, &device), camera(2, &device), Some(&t), 1);
        let dn = out.dn.as_ref().unwrap();
        let mut loss = loss_of(&out.encoder);
        for layer in out.layers.iter().chain(&dn.layers) {
            loss = loss + loss_of(layer);
        }
        let grads = loss.backward();
        let (seen, bad) = params_without_gradient(&head, &grads);
        assert!(seen > 50, "{seen}");
        assert!(bad.is_empty(), "no gradient: {bad:?}");
    }

    /// Look forward twice: with `u = Δb_1 + σ⁻¹(b'_0)` the layer-2 box is `σ(u)`, and
    /// `b'_0 = σ(Δb_0 + σ⁻¹(b_init))` is not detached. The last box layer's bias enters both
    /// `Δb_0` and `Δb_1` (shared head) and nothing else that reaches the layer-2 boxes
    /// (the next reference is detached), so `∂ Σ σ(u) / ∂ bias_c = 2 Σ σ(u_c)(1 − σ(u_c))`;
    /// without look forward twice the factor would be 1.
    #[test]
    fn layer_two_box_loss_trains_layer_one_refinement() {
        let device = Device::flex().autodiff();
        let head = perturbed(tiny().init(&device), 0.05, 2);
        let out = head.forward(levels(2, 3, &device), camera(2, &device), None, 0);
        let boxes = out.layers[1].boxes.clone();
        let grads = boxes.clone().sum().backward();
        let bias = head.decoder.box_head_last_bias();
        let got = bias
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let s = boxes.detach();
        let slope = (s.clone() * s.neg().add_scalar(1.0))
            .sum_dim(1)
            .sum_dim(0)
            .reshape([4]);
        let slope = slope.into_data().try_to_vec::<f32>().unwrap();
        for c in 0..4 {
            let ratio = got[c] / slope[c];
            assert!(
                (ratio - 2.0).abs() < 1e-3,
                "coordinate {c}: {got:?} vs slope {slope:?}"
            );
        }
        // And the decoder's first layer is trained by layer 2's boxes.
        let (_, bad) = params_without_gradient(&head.decoder, &grads);
        assert!(!bad.iter().any(|p| p.starts_with("layers.0")), "{bad:?}");
    }
}
