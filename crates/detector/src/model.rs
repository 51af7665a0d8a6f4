//! The detector (paper §2.3): per-modality backbones, dynamic fusion + FPN, the DINO head.
//!
//! ```text
//! LiDAR pillars ─ PointPillar (PV) ─┐
//! radar pillars ─ PointPillar (PV) ─┼─ modality dropout ─ dynamic fusion ─ FPN ─ DINO ─ class, 2D, 3D
//! image ───────── YOLOX-PAFPN ──────┘   (s8 fused; s16, s32 from the image)
//! ```

use burn::prelude::*;
use stalefusion_data::SampleBatch;
use stalefusion_dino::criterion::{LossKind, LossSource, LossTerm};
use stalefusion_dino::{
    Criterion, DepthMap, DinoHead, DinoOutput, ImageTargets, Losses, postprocess,
};
use stalefusion_fusion::{CameraFeatures, FusionInputs, FusionNeck, Modality, ModalityDropout};
use stalefusion_geom::Detection;
use stalefusion_pillars::PillarEncoder;
use stalefusion_yolox::Yolox;

use crate::config::DetectorConfig;
use crate::dense::DenseAuxHead;
use crate::error::DetectorError;
use crate::targets::image_targets;

/// Column of the LiDAR point features holding the depth `z` (camera frame, metres), as the
/// data pipeline lays them out (`stalefusion_data::LIDAR_FEATURES`).
pub use stalefusion_data::LIDAR_DEPTH_FEATURE;

impl DetectorConfig {
    /// Builds the detector on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails (configs from [`crate::ModelConfig::resolve`]
    /// are validated).
    pub fn init(&self, device: &Device) -> Detector {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        let k = self.head.num_classes;
        Detector {
            lidar: self.lidar.init(device),
            radar: self.radar.init(device),
            backbone: self.backbone.init(device),
            neck: self.neck.init(device),
            head: self.head.init(device),
            dense_fused: (self.dense.fused_weight > 0.0).then(|| {
                let d = &self.dense;
                d.init_head(self.neck.out_channels, k, d.fused_weight, device)
            }),
            dense_camera: (self.dense.camera_weight > 0.0).then(|| {
                let d = &self.dense;
                d.init_head(self.neck.camera_channels[0], k, d.camera_weight, device)
            }),
        }
    }

    /// The training criterion of this config.
    pub fn criterion(&self) -> Criterion {
        self.criterion.init()
    }

    /// The training-time modality dropout of this config.
    pub fn modality_dropout(&self) -> ModalityDropout {
        self.dropout.init()
    }
}

/// What a forward pass drops and denoises.
#[derive(Debug, Clone, Copy, Default)]
pub struct ForwardOptions<'a> {
    /// Per-sample modality dropout (training): `Some(m)` zeroes modality `m` of that sample.
    pub dropout: Option<&'a [Option<Modality>]>,
    /// Modalities dropped for every sample (inference; the paper's Exp. 3, or a camera-only
    /// run with LiDAR and radar dropped).
    pub drop: &'a [Modality],
    /// Ground truth for the denoising queries (training).
    pub targets: Option<&'a [ImageTargets]>,
    /// Seed of the denoising noise.
    pub seed: u64,
}

impl ForwardOptions<'_> {
    /// Whether modality `m` is dropped in each of `batch` samples: for all of them by
    /// [`Self::drop`], or for one by its [`Self::dropout`] choice.
    pub fn dropped(&self, m: Modality, batch: usize) -> Vec<bool> {
        let all = self.drop.contains(&m);
        (0..batch)
            .map(|i| all || self.dropout.and_then(|c| c.get(i).copied().flatten()) == Some(m))
            .collect()
    }
}

/// The stalefusion detector; see the [module docs](self).
#[derive(Module, Debug)]
pub struct Detector {
    /// LiDAR PointPillar encoder.
    pub lidar: PillarEncoder,
    /// Radar PointPillar encoder.
    pub radar: PillarEncoder,
    /// YOLOX-PAFPN image backbone.
    pub backbone: Yolox,
    /// Dynamic fusion + FPN.
    pub neck: FusionNeck,
    /// DINO head.
    pub head: DinoHead,
    /// Dense auxiliary head on the fused stride-8 map (training only).
    pub dense_fused: Option<DenseAuxHead>,
    /// Dense auxiliary head on the camera's stride-8 features (training only).
    pub dense_camera: Option<DenseAuxHead>,
}

/// A forward pass's output with the stride-8 maps the dense heads read.
struct Forward {
    out: DinoOutput,
    fused_s8: Tensor<4>,
    /// The camera's stride-8 features before any modality dropout.
    camera_s8: Tensor<4>,
}

impl Detector {
    /// The backbones' outputs, before fusion (after any dropout in `opts`).
    pub fn backbone_features(
        &self,
        batch: &SampleBatch,
        opts: &ForwardOptions,
    ) -> Result<FusionInputs, DetectorError> {
        Ok(self.features(batch, opts)?.0)
    }

    /// [`Self::backbone_features`] and the camera's stride-8 map before the dropout.
    fn features(
        &self,
        batch: &SampleBatch,
        opts: &ForwardOptions,
    ) -> Result<(FusionInputs, Tensor<4>), DetectorError> {
        let (gh, gw) = self.lidar.grid();
        if batch.grid != (gh, gw) {
            return Err(DetectorError::Batch(format!(
                "pillar grid {:?}, the model was built for {:?}",
                batch.grid,
                (gh, gw)
            )));
        }
        let image = self.backbone.forward(batch.image.clone());
        let camera_s8 = image.s8.clone();
        let mut inputs = FusionInputs {
            lidar: self
                .lidar
                .forward(batch.lidar_points.clone(), batch.lidar_mask.clone()),
            radar: self
                .radar
                .forward(batch.radar_points.clone(), batch.radar_mask.clone()),
            camera: CameraFeatures {
                s8: image.s8,
                s16: image.s16,
                s32: image.s32,
            },
        };
        if let Some(choices) = opts.dropout {
            inputs = inputs.drop_per_sample(choices);
        }
        for &m in opts.drop {
            inputs = inputs.drop_modality(m);
        }
        Ok((inputs, camera_s8))
    }

    /// The LiDAR's [`DepthMap`]: per pillar the nearest real point's depth (`z`, camera frame),
    /// none for samples whose LiDAR is dropped (`opts`), so a dropped LiDAR tells the head
    /// nothing through the depth either. With the head's [`depth_fine_cells`] also at 2x and
    /// 4x the grid's resolution, from each point's pixel in its cell (`du, dv`).
    ///
    /// [`depth_fine_cells`]: stalefusion_dino::DinoHead::depth_fine_cells
    pub fn lidar_depth_map(&self, batch: &SampleBatch, opts: &ForwardOptions) -> DepthMap {
        // The loader built the maps (`SampleBatch::lidar_nearest`); a dropped LiDAR's are
        // zeroed, so its cells read the prior like cells without a point.
        let b = batch.batch_size();
        let keep: Vec<f32> = opts
            .dropped(Modality::Lidar, b)
            .into_iter()
            .map(|dropped| if dropped { 0.0 } else { 1.0 })
            .collect();
        let keep = Tensor::<2>::from_data(
            TensorData::new(keep, [b, 1]),
            &batch.lidar_nearest[0].device(),
        );
        let level = |l: usize| batch.lidar_nearest[l].clone() * keep.clone();
        let map = DepthMap::from_nearest(level(0), batch.grid, self.head.ln_depth_prior());
        if !self.head.depth_fine_cells() {
            return map;
        }
        map.with_fine_levels(vec![level(1), level(2)])
    }

    /// The full forward pass.
    pub fn forward(
        &self,
        batch: &SampleBatch,
        opts: &ForwardOptions,
    ) -> Result<DinoOutput, DetectorError> {
        Ok(self.forward_all(batch, opts)?.out)
    }

    fn forward_all(
        &self,
        batch: &SampleBatch,
        opts: &ForwardOptions,
    ) -> Result<Forward, DetectorError> {
        let (inputs, camera_s8) = self.features(batch, opts)?;
        let depth = self
            .head
            .uses_depth_map()
            .then(|| self.lidar_depth_map(batch, opts));
        let f = self.neck.forward(inputs);
        let fused_s8 = f.s8.clone();
        let out = self.head.forward_with_depth(
            vec![f.s8, f.s16, f.s32],
            batch.intrinsics.clone(),
            depth.as_ref(),
            opts.targets,
            opts.seed,
        );
        Ok(Forward {
            out,
            fused_s8,
            camera_s8,
        })
    }

    /// One training forward pass and its losses: modality dropout drawn from `seed`,
    /// denoising queries from the batch's targets.
    pub fn loss(
        &self,
        batch: &SampleBatch,
        criterion: &Criterion,
        dropout: &ModalityDropout,
        seed: u64,
    ) -> Result<Losses, DetectorError> {
        let targets = image_targets(batch)?;
        let choices = dropout.sample_seeded(batch.batch_size(), seed);
        let opts = ForwardOptions {
            dropout: Some(&choices),
            drop: &[],
            targets: Some(&targets),
            seed: seed ^ 0x9e37_79b9_7f4a_7c15,
        };
        let f = self.forward_all(batch, &opts)?;
        let mut losses = criterion.forward(&f.out, &targets);
        let dense = [
            (&self.dense_fused, f.fused_s8, LossSource::DenseFused),
            (&self.dense_camera, f.camera_s8, LossSource::DenseCamera),
        ];
        for (head, map, source) in dense {
            let Some(head) = head else { continue };
            let (focal, l1, weight) = head.losses(map, &targets, batch.image_size);
            losses.total = losses.total + (focal.clone() + l1.clone()).mul_scalar(weight);
            losses.terms.push(LossTerm {
                source,
                kind: LossKind::Class,
                value: focal,
            });
            losses.terms.push(LossTerm {
                source,
                kind: LossKind::Bbox,
                value: l1,
            });
        }
        Ok(losses)
    }

    /// The camera pre-training loss: the image backbone and the dense camera head alone
    /// (LiDAR, radar, fusion and DINO are not run). Errors without a dense camera head.
    pub fn camera_loss(&self, batch: &SampleBatch) -> Result<Losses, DetectorError> {
        let head = self.dense_camera.as_ref().ok_or_else(|| {
            DetectorError::Invalid(
                "camera pre-training needs the dense camera head ([loss] dense_camera_weight \
                 > 0)"
                    .into(),
            )
        })?;
        let targets = image_targets(batch)?;
        let image = self.backbone.forward(batch.image.clone());
        let (focal, l1, weight) = head.losses(image.s8, &targets, batch.image_size);
        let num_boxes = targets
            .iter()
            .map(|t| t.ignore.iter().filter(|&&i| !i).count())
            .sum::<usize>()
            .max(1) as f32;
        Ok(Losses {
            total: (focal.clone() + l1.clone()).mul_scalar(weight),
            terms: vec![
                LossTerm {
                    source: LossSource::DenseCamera,
                    kind: LossKind::Class,
                    value: focal,
                },
                LossTerm {
                    source: LossSource::DenseCamera,
                    kind: LossKind::Bbox,
                    value: l1,
                },
            ],
            num_boxes,
        })
    }

    /// Detections per image (pixels, camera frame), optionally with a modality dropped.
    pub fn detect(
        &self,
        batch: &SampleBatch,
        drop: &[Modality],
        cfg: &DetectorConfig,
    ) -> Result<Vec<Vec<Detection>>, DetectorError> {
        let opts = ForwardOptions {
            drop,
            ..Default::default()
        };
        let out = self.forward(batch, &opts)?;
        let (w, h) = batch.image_size;
        Ok(postprocess(out.last(), &cfg.postprocess)
            .into_iter()
            .map(|dets| {
                dets.iter()
                    .filter_map(|d| stalefusion_dino::to_detection(d, (w, h)))
                    .collect()
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_depth_column_is_z() {
        assert_eq!(
            stalefusion_data::LIDAR_FEATURES[super::LIDAR_DEPTH_FEATURE],
            "z"
        );
    }
}
