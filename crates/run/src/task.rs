//! The detector as a [`TrainTask`]: batches from the training dataset in a seeded order
//! (step `s` is batch `s mod n` of epoch `s / n`), the DINO losses, and two parameter groups
//! (the image backbone at `backbone_lr_factor`, everything else at the full rate).

use std::sync::Arc;

use burn::prelude::*;
use burn::tensor::Gradients;
use stalefusion_data::{Dataset, Loader, LoaderConfig, to_tensors};
use stalefusion_detector::{Detector, DetectorConfig};
use stalefusion_dino::Criterion;
use stalefusion_fusion::ModalityDropout;

use stalefusion_train::{GradGroup, StepInfo, StepLoss, TrainError, TrainTask, split_by_path};

/// Trains a [`Detector`] on a dataset.
pub struct DetectorTask {
    dataset: Arc<Dataset>,
    loader_cfg: LoaderConfig,
    loader: Option<Loader>,
    /// `(epoch, next batch)` of `loader`.
    position: (u64, usize),
    batches_per_epoch: usize,
    criterion: Criterion,
    dropout: ModalityDropout,
    device: Device,
    backbone_lr_factor: f64,
    fingerprint: String,
    /// Samples that failed to assemble so far (damaged messages), for the summary.
    pub failed_samples: usize,
}

impl DetectorTask {
    /// A task over `dataset` for the model `cfg`, batches on `device` (an autodiff device).
    pub fn new(
        dataset: Arc<Dataset>,
        loader_cfg: LoaderConfig,
        cfg: &DetectorConfig,
        backbone_lr_factor: f64,
        device: Device,
        fingerprint: String,
    ) -> Result<Self, TrainError> {
        let batches_per_epoch = dataset.len() / loader_cfg.batch_size.max(1);
        if batches_per_epoch == 0 {
            return Err(TrainError::task(format!(
                "the training set has {} samples, fewer than one batch of {}",
                dataset.len(),
                loader_cfg.batch_size
            )));
        }
        Ok(Self {
            dataset,
            loader_cfg,
            loader: None,
            position: (0, 0),
            batches_per_epoch,
            criterion: cfg.criterion(),
            dropout: cfg.modality_dropout(),
            device,
            backbone_lr_factor,
            fingerprint,
            failed_samples: 0,
        })
    }

    /// Batches per epoch (the last partial batch is left out).
    pub fn batches_per_epoch(&self) -> usize {
        self.batches_per_epoch
    }

    fn next_samples(&mut self, step: u64) -> Result<Vec<stalefusion_data::Sample>, TrainError> {
        let n = self.batches_per_epoch as u64;
        let want = (step / n, (step % n) as usize);
        if self.loader.is_none() || self.position != want {
            self.loader = Some(
                Loader::starting_at(
                    self.dataset.clone(),
                    self.loader_cfg.clone(),
                    want.0,
                    want.1,
                )
                .map_err(|e| TrainError::task(e.to_string()))?,
            );
        }
        let batch = self
            .loader
            .as_mut()
            .and_then(Iterator::next)
            .ok_or_else(|| TrainError::task(format!("no batch for step {step}")))?;
        self.position = if want.1 + 1 >= self.batches_per_epoch {
            (want.0 + 1, 0)
        } else {
            (want.0, want.1 + 1)
        };
        if self.position.1 == 0 {
            self.loader = None;
        }
        self.failed_samples += batch.failed.len();
        if batch.samples.is_empty() {
            return Err(TrainError::task(format!(
                "step {step}: no sample of the batch assembled: {:?}",
                batch.failed
            )));
        }
        Ok(batch.samples)
    }
}

impl TrainTask for DetectorTask {
    type Model = Detector;

    fn loss(&mut self, model: &Detector, info: StepInfo) -> Result<StepLoss, TrainError> {
        let samples = self.next_samples(info.step)?;
        let batch =
            to_tensors(&samples, &self.device).map_err(|e| TrainError::task(e.to_string()))?;
        let losses = model
            .loss(&batch, &self.criterion, &self.dropout, info.seed_for(1))
            .map_err(|e| TrainError::task(e.to_string()))?;
        let values = losses.values();
        Ok(StepLoss {
            total: losses.total,
            terms: values.terms,
        })
    }

    fn param_groups(&self, model: &Detector, grads: Gradients) -> Vec<GradGroup> {
        split_by_path(
            model,
            grads,
            &[
                ("backbone", self.backbone_lr_factor, "backbone"),
                ("rest", 1.0, ""),
            ],
        )
    }

    fn batch_size(&self) -> usize {
        self.loader_cfg.batch_size
    }

    fn fingerprint(&self) -> String {
        self.fingerprint.clone()
    }
}
