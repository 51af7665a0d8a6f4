//! Model configuration: the user-facing TOML ([`ModelConfig`], the presets in
//! `configs/model/`) and the resolved Burn config ([`DetectorConfig`]) that builds the model
//! and is saved next to its weights.
//!
//! ```toml
//! preset = "tiny"
//! modality_dropout = 0.2
//! [backbone]
//! yolox = "nano"          # nano | tiny | s; depth / width / depthwise override it
//! [pillars]
//! lidar_widths = [32]
//! radar_widths = [16]
//! [fusion]
//! fused_channels = 64
//! [head]
//! d_model = 64            # also the FPN's output channels
//! num_heads = 4
//! ...
//! ```

use std::path::Path;

use burn::config::Config;
use serde::{Deserialize, Serialize};
use stalefusion_config::ConfigError;
use stalefusion_data::{
    LIDAR_FEATURES, PILLAR_EXTRA_FEATURES, RADAR_FEATURES, SampleConfig, point_feature_scale,
};
use stalefusion_dino::{
    Center3d, CriterionConfig, DinoHeadConfig, MatcherConfig, PostprocessConfig,
};
use stalefusion_fusion::{FusionNeckConfig, ModalityDropoutConfig};
use stalefusion_pillars::PillarEncoderConfig;
use stalefusion_yolox::{YoloxConfig, YoloxPreset};

use crate::dense::DenseAuxConfig;
use crate::error::DetectorError;

/// Extra per-point features the pillar binning appends (pillar-centre offsets and the like,
/// see the data crate's `pillars` module: `D = F + 5`).
pub const PILLAR_AUGMENTED_FEATURES: usize = 5;

/// The stride of the pillar grid and of the finest fused level.
pub const STRIDE: usize = 8;

/// The built-in presets, by name, as shipped in `configs/model/`.
pub const PRESETS: [(&str, &str); 3] = [
    ("tiny", include_str!("../../../configs/model/tiny.toml")),
    ("small", include_str!("../../../configs/model/small.toml")),
    ("paper", include_str!("../../../configs/model/paper.toml")),
];

/// The image backbone section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneSection {
    /// YOLOX size preset: `nano`, `tiny` or `s`.
    #[serde(default = "default_yolox")]
    pub yolox: String,
    /// Depth multiplier overriding the preset's.
    #[serde(default)]
    pub depth: Option<f64>,
    /// Width multiplier overriding the preset's.
    #[serde(default)]
    pub width: Option<f64>,
    /// Depthwise convolutions (YOLOX-nano) overriding the preset's.
    #[serde(default)]
    pub depthwise: Option<bool>,
}

fn default_yolox() -> String {
    "nano".into()
}

impl Default for BackboneSection {
    fn default() -> Self {
        Self {
            yolox: default_yolox(),
            depth: None,
            width: None,
            depthwise: None,
        }
    }
}

/// The PointPillar encoders' section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PillarsSection {
    /// PFN widths of the LiDAR encoder; the last is `C_L`.
    pub lidar_widths: Vec<usize>,
    /// PFN widths of the radar encoder; the last is `C_R`.
    pub radar_widths: Vec<usize>,
    /// Multiply every point feature by its fixed scale
    /// ([`stalefusion_data::point_feature_scale`], docs/data.md) before the first PFN layer.
    #[serde(default = "yes")]
    pub scale_features: bool,
    /// PFN batch-norm statistics over the real points only, not the padding.
    #[serde(default = "yes")]
    pub real_point_norm: bool,
}

fn yes() -> bool {
    true
}

/// The fusion neck's section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionSection {
    /// Channels of the fused stride-8 map `C_F`.
    pub fused_channels: usize,
}

/// The DINO head's section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadSection {
    /// Transformer width; also the FPN's output channels.
    pub d_model: usize,
    /// Attention heads `M`.
    pub num_heads: usize,
    /// Sampling points per head and level `P`.
    pub num_points: usize,
    /// Feature levels `L` (the FPN gives 3; more are made by stride-2 convolutions).
    pub num_levels: usize,
    /// Encoder layers.
    pub enc_layers: usize,
    /// Decoder layers.
    pub dec_layers: usize,
    /// Hidden width of the feed-forward blocks.
    pub ffn_dim: usize,
    /// Object queries (the top-K encoder proposals).
    pub num_queries: usize,
    /// Denoising queries budget (DINO's `dn_number`); 0 disables denoising.
    #[serde(default = "default_dn_number")]
    pub dn_number: usize,
    /// Probability scale of label noise in denoising queries.
    #[serde(default = "default_label_noise")]
    pub label_noise_ratio: f64,
    /// Box noise scale `λ` of denoising queries.
    #[serde(default = "default_box_noise")]
    pub box_noise_scale: f64,
    /// GroupNorm groups of the input projections.
    #[serde(default = "default_norm_groups")]
    pub norm_groups: usize,
    /// How the 3D head places a box's centre: `"reference"` (anchored to the query's 2D box,
    /// depth refined from `depth_prior_m`) or `"absolute"` (regressed from the query state
    /// alone, the head before the anchor existed).
    #[serde(default = "default_center3d")]
    pub center3d: Center3d,
    /// Depth prior of `center3d = "reference"`, metres (about the training data's typical
    /// object depth).
    #[serde(default = "default_depth_prior_m")]
    pub depth_prior_m: f64,
    /// With `center3d = "reference"`: start each query's depth at the nearest LiDAR point
    /// of the cell under its initial reference centre (none when the LiDAR is dropped), else at
    /// `depth_prior_m`.
    #[serde(default = "default_depth_from_points")]
    pub depth_from_points: bool,
    /// With `depth_from_points`: every decoder layer reads that depth under its own
    /// predicted 2D box and regresses its depth from there, instead of reading it once under
    /// the initial reference box and refining layer to layer.
    #[serde(default = "default_depth_per_layer")]
    pub depth_per_layer: bool,
    /// With `depth_from_points`: a box reads the nearest point of the coarsest of the
    /// stride-8 cell, its half or its quarter that is no larger than half the box's shorter
    /// side (the next coarser where that one is empty), so a far object's depth is not the
    /// ground beside it.
    #[serde(default = "default_depth_fine_cells")]
    pub depth_fine_cells: bool,
}

fn default_center3d() -> Center3d {
    DinoHeadConfig::new(0).center3d
}
fn default_depth_prior_m() -> f64 {
    f64::from(DinoHeadConfig::new(0).depth_prior_m)
}
fn default_depth_from_points() -> bool {
    DinoHeadConfig::new(0).depth_from_points
}
fn default_depth_per_layer() -> bool {
    DinoHeadConfig::new(0).depth_per_layer
}
fn default_depth_fine_cells() -> bool {
    DinoHeadConfig::new(0).depth_fine_cells
}

fn default_dn_number() -> usize {
    DinoHeadConfig::new(0).dn_number
}
fn default_label_noise() -> f64 {
    f64::from(DinoHeadConfig::new(0).label_noise_ratio)
}
fn default_box_noise() -> f64 {
    f64::from(DinoHeadConfig::new(0).box_noise_scale)
}
fn default_norm_groups() -> usize {
    DinoHeadConfig::new(0).norm_groups
}

/// Loss weights and matching costs (DINO defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossSection {
    /// Focal class loss weight.
    pub weight_class: f32,
    /// L1 2D box loss weight.
    pub weight_bbox: f32,
    /// GIoU loss weight.
    pub weight_giou: f32,
    /// L1 loss weight of the encoded 3D box and velocity.
    pub weight_3d: f32,
    /// Matching cost of the focal class term.
    pub cost_class: f32,
    /// Matching cost of the L1 2D box term.
    pub cost_bbox: f32,
    /// Matching cost of the GIoU term.
    pub cost_giou: f32,
    /// Matching cost of the 3D L1 term (0 leaves 3D out of the matching).
    pub cost_3d: f32,
    /// Auxiliary losses on every decoder layer but the last.
    pub aux_loss: bool,
    /// The encoder proposals' loss.
    pub encoder_loss: bool,
    /// The denoising queries' loss.
    pub dn_loss: bool,
    /// Weight of the dense auxiliary head on the fused stride-8 map (training only,
    /// [`crate::dense`]); 0 builds no such head.
    pub dense_fused_weight: f32,
    /// Weight of the dense auxiliary head on the camera's stride-8 features; 0: none.
    pub dense_camera_weight: f32,
}

/// The defaults are the Burn configs' ([`CriterionConfig`], [`MatcherConfig`],
/// [`DenseAuxConfig`]), so a default lives in one place.
impl Default for LossSection {
    fn default() -> Self {
        let c = CriterionConfig::new();
        let m = &c.matcher;
        let dense = DenseAuxConfig::new();
        Self {
            weight_class: c.weight_class,
            weight_bbox: c.weight_bbox,
            weight_giou: c.weight_giou,
            weight_3d: c.weight_3d,
            cost_class: m.cost_class,
            cost_bbox: m.cost_bbox,
            cost_giou: m.cost_giou,
            cost_3d: m.cost_3d,
            aux_loss: c.aux_loss,
            encoder_loss: c.encoder_loss,
            dn_loss: c.dn_loss,
            dense_fused_weight: dense.fused_weight,
            dense_camera_weight: dense.camera_weight,
        }
    }
}

/// Turning predictions into detections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PostprocessSection {
    /// Detections kept per image before the threshold (top-k over queries × classes).
    pub top_k: usize,
    /// Smallest score kept.
    pub score_threshold: f32,
    /// Circle NMS radius in the bird's-eye view per class (`[Car, Cyc, Ped]`, metres; empty
    /// or 0: none): a detection this close to a higher-scored one of its class is dropped.
    pub nms_radius_m: Vec<f32>,
}

/// The defaults are [`PostprocessConfig`]'s.
impl Default for PostprocessSection {
    fn default() -> Self {
        let p = PostprocessConfig::new();
        Self {
            top_k: p.top_k,
            score_threshold: p.score_threshold,
            nms_radius_m: p.nms_radius_m,
        }
    }
}

/// A model description as written in `configs/model/*.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The preset's name; checkpoints remember it, so loading weights into another preset is
    /// refused with both names.
    pub preset: String,
    /// Probability that a training sample loses one modality's features (paper: 0.2).
    #[serde(default = "default_dropout")]
    pub modality_dropout: f64,
    /// Image backbone.
    #[serde(default)]
    pub backbone: BackboneSection,
    /// Point-cloud encoders.
    pub pillars: PillarsSection,
    /// Fusion neck.
    pub fusion: FusionSection,
    /// DINO head.
    pub head: HeadSection,
    /// Losses and matching.
    #[serde(default)]
    pub loss: LossSection,
    /// Post-processing.
    #[serde(default)]
    pub postprocess: PostprocessSection,
}

fn default_dropout() -> f64 {
    ModalityDropoutConfig::new().prob
}

/// The scale of each of the `features` pillar input columns of a modality whose point
/// features are `base` (the data pipeline drops only trailing columns, e.g. `dt`, and appends
/// [`PILLAR_EXTRA_FEATURES`]).
fn point_feature_scales(base: &[&str], features: usize) -> Result<Vec<f32>, DetectorError> {
    let own = features
        .checked_sub(PILLAR_EXTRA_FEATURES.len())
        .filter(|&n| n <= base.len())
        .ok_or_else(|| {
            DetectorError::Invalid(format!(
                "{features} pillar features do not fit the point features {base:?} plus {:?}",
                PILLAR_EXTRA_FEATURES
            ))
        })?;
    Ok(base[..own]
        .iter()
        .chain(PILLAR_EXTRA_FEATURES.iter())
        .map(|name| point_feature_scale(name))
        .collect())
}

/// What the data pipeline feeds the model: image size and point features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputLayout {
    /// Image width `W`, pixels (a multiple of 32).
    pub image_width: usize,
    /// Image height `H`, pixels (a multiple of 32).
    pub image_height: usize,
    /// Augmented LiDAR point features `D_L`.
    pub lidar_features: usize,
    /// Augmented radar point features `D_R`.
    pub radar_features: usize,
}

impl InputLayout {
    /// The layout the data pipeline produces with `cfg` for `(width, height)` images.
    pub fn from_sample_config(cfg: &SampleConfig, image_size: (usize, usize)) -> Self {
        Self {
            image_width: image_size.0,
            image_height: image_size.1,
            lidar_features: cfg.lidar_feature_names().len() + PILLAR_AUGMENTED_FEATURES,
            radar_features: cfg.radar_feature_names().len() + PILLAR_AUGMENTED_FEATURES,
        }
    }

    /// The pillar grid `(H/8, W/8)`.
    pub fn grid(&self) -> (usize, usize) {
        (self.image_height / STRIDE, self.image_width / STRIDE)
    }
}

impl ModelConfig {
    /// Reads a model TOML; unknown keys are errors naming the key and the file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        stalefusion_config::load(path)
    }

    /// A built-in preset (`tiny`, `small`, `paper`), or a path to a TOML file.
    pub fn preset_or_file(name: &str) -> Result<Self, DetectorError> {
        if let Some((_, text)) = PRESETS.iter().find(|(n, _)| *n == name) {
            let origin = Path::new("configs/model").join(format!("{name}.toml"));
            return Ok(stalefusion_config::from_str(text, &origin)?);
        }
        let path = Path::new(name);
        if path.exists() {
            return Ok(Self::load(path)?);
        }
        Err(DetectorError::UnknownPreset {
            name: name.to_string(),
            known: PRESETS.iter().map(|(n, _)| n.to_string()).collect(),
        })
    }

    fn yolox(&self) -> Result<YoloxConfig, DetectorError> {
        let preset = match self.backbone.yolox.as_str() {
            "nano" => YoloxPreset::Nano,
            "tiny" => YoloxPreset::Tiny,
            "s" => YoloxPreset::S,
            other => {
                return Err(DetectorError::Invalid(format!(
                    "backbone.yolox = {other:?}: expected \"nano\", \"tiny\" or \"s\""
                )));
            }
        };
        let mut cfg = preset.config();
        if let Some(depth) = self.backbone.depth {
            cfg.depth = depth;
        }
        if let Some(width) = self.backbone.width {
            cfg.width = width;
        }
        if let Some(depthwise) = self.backbone.depthwise {
            cfg.depthwise = depthwise;
        }
        Ok(cfg)
    }

    /// Resolves this description for inputs of `layout` into the config that builds the
    /// model; every part is validated.
    pub fn resolve(&self, layout: &InputLayout) -> Result<DetectorConfig, DetectorError> {
        if !layout.image_width.is_multiple_of(32) || !layout.image_height.is_multiple_of(32) {
            return Err(DetectorError::Invalid(format!(
                "the image is {} x {} pixels; the backbone needs multiples of 32",
                layout.image_width, layout.image_height
            )));
        }
        let (grid_h, grid_w) = layout.grid();
        let pillars = &self.pillars;
        let encoder = |base: &[&str], features: usize, widths: &[usize]| {
            let scale = if pillars.scale_features {
                point_feature_scales(base, features)?
            } else {
                Vec::new()
            };
            Ok::<_, DetectorError>(
                PillarEncoderConfig::new(features, grid_h, grid_w)
                    .with_widths(widths.to_vec())
                    .with_input_scale(scale)
                    .with_real_point_norm(pillars.real_point_norm),
            )
        };
        let lidar = encoder(
            &LIDAR_FEATURES,
            layout.lidar_features,
            &pillars.lidar_widths,
        )?;
        let radar = encoder(
            &RADAR_FEATURES,
            layout.radar_features,
            &pillars.radar_widths,
        )?;
        let backbone = self.yolox()?;
        let camera_channels = backbone.channels().map_err(invalid)?.out;
        let h = &self.head;
        let neck = FusionNeckConfig::new(
            lidar.out_channels(),
            radar.out_channels(),
            camera_channels,
            self.fusion.fused_channels,
            h.d_model,
        );
        let head = DinoHeadConfig {
            in_channels: h.d_model,
            num_input_levels: 3,
            num_levels: h.num_levels,
            d_model: h.d_model,
            num_heads: h.num_heads,
            num_points: h.num_points,
            enc_layers: h.enc_layers,
            dec_layers: h.dec_layers,
            ffn_dim: h.ffn_dim,
            num_queries: h.num_queries,
            num_classes: stalefusion_geom::Class::ALL.len(),
            dn_number: h.dn_number,
            label_noise_ratio: h.label_noise_ratio as f32,
            box_noise_scale: h.box_noise_scale as f32,
            norm_groups: h.norm_groups,
            center3d: h.center3d,
            depth_prior_m: h.depth_prior_m as f32,
            depth_from_points: h.depth_from_points,
            depth_per_layer: h.depth_per_layer,
            depth_fine_cells: h.depth_fine_cells,
        };
        let l = &self.loss;
        let matcher = MatcherConfig::new()
            .with_cost_class(l.cost_class)
            .with_cost_bbox(l.cost_bbox)
            .with_cost_giou(l.cost_giou)
            .with_cost_3d(l.cost_3d);
        let criterion = CriterionConfig::new()
            .with_matcher(matcher)
            .with_weight_class(l.weight_class)
            .with_weight_bbox(l.weight_bbox)
            .with_weight_giou(l.weight_giou)
            .with_weight_3d(l.weight_3d)
            .with_aux_loss(l.aux_loss)
            .with_encoder_loss(l.encoder_loss)
            .with_dn_loss(l.dn_loss);
        let postprocess = PostprocessConfig::new()
            .with_top_k(self.postprocess.top_k)
            .with_score_threshold(self.postprocess.score_threshold)
            .with_nms_radius_m(self.postprocess.nms_radius_m.clone());
        let cfg = DetectorConfig {
            preset: self.preset.clone(),
            layout: *layout,
            lidar,
            radar,
            backbone,
            neck,
            head,
            criterion,
            dropout: ModalityDropoutConfig::new().with_prob(self.modality_dropout),
            postprocess,
            dense: DenseAuxConfig::new()
                .with_fused_weight(l.dense_fused_weight)
                .with_camera_weight(l.dense_camera_weight)
                .with_depth_prior_m(self.head.depth_prior_m as f32),
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

fn invalid(err: impl std::fmt::Display) -> DetectorError {
    DetectorError::Invalid(err.to_string())
}

/// The resolved model configuration: everything needed to build the [`crate::Detector`],
/// saved as JSON next to its weights.
#[derive(Config, Debug)]
pub struct DetectorConfig {
    /// The preset name the model was built from.
    pub preset: String,
    /// The inputs the model was built for.
    pub layout: InputLayout,
    /// LiDAR PointPillar encoder.
    pub lidar: PillarEncoderConfig,
    /// Radar PointPillar encoder.
    pub radar: PillarEncoderConfig,
    /// YOLOX-PAFPN image backbone.
    pub backbone: YoloxConfig,
    /// Dynamic fusion + FPN.
    pub neck: FusionNeckConfig,
    /// DINO head.
    pub head: DinoHeadConfig,
    /// Training criterion.
    pub criterion: CriterionConfig,
    /// Feature-level modality dropout during training.
    pub dropout: ModalityDropoutConfig,
    /// Post-processing.
    pub postprocess: PostprocessConfig,
    /// Dense one-to-many auxiliary heads (training only).
    pub dense: DenseAuxConfig,
}

impl DetectorConfig {
    /// Checks every part and that they fit together.
    pub fn validate(&self) -> Result<(), DetectorError> {
        self.lidar.validate().map_err(invalid)?;
        self.radar.validate().map_err(invalid)?;
        self.backbone.validate().map_err(invalid)?;
        self.neck.validate().map_err(invalid)?;
        self.head.validate().map_err(invalid)?;
        self.dropout.validate().map_err(invalid)?;
        if self.head.in_channels != self.neck.out_channels {
            return Err(DetectorError::Invalid(format!(
                "the head takes {} channels, the neck gives {}",
                self.head.in_channels, self.neck.out_channels
            )));
        }
        Ok(())
    }

    /// A short description of where two configs differ (the first differing top-level part),
    /// `None` when they are equal.
    pub fn difference(&self, other: &DetectorConfig) -> Option<String> {
        let a = serde_json::to_value(self).ok()?;
        let b = serde_json::to_value(other).ok()?;
        let (serde_json::Value::Object(a), serde_json::Value::Object(b)) = (a, b) else {
            return None;
        };
        a.iter().find(|(k, v)| b.get(*k) != Some(v)).map(|(k, v)| {
            let w = b.get(k).cloned().unwrap_or(serde_json::Value::Null);
            format!("{k}: {v} vs {w}")
        })
    }
}
