//! The detector as a [`TrainTask`]: batches from the training dataset in a seeded order
//! (step `s` is batch `s mod n` of epoch `s / n`), the DINO losses, and two parameter groups
//! (the image backbone at `backbone_lr_factor`, everything else at the full rate).
//!
//! Data parallel: with several devices, each step's batch is split into one contiguous chunk
//! per device; every device runs a replica of the model (moved with `to_device`, which keeps
//! the autodiff graph, so the gradients of all chunks land on the model's parameters) on its
//! chunk, and the chunk losses are combined weighted by their share of the batch's objects.
//! The DINO losses are sums over objects divided by the object count, so the combined loss
//! equals the whole batch's up to batch-norm statistics (per chunk) and the layout of the
//! denoising groups (per chunk).

use std::sync::Arc;

use burn::prelude::*;
use burn::tensor::Gradients;
use stalefusion_data::{Dataset, Loader, LoaderConfig, to_tensors};
use stalefusion_detector::{Detector, DetectorConfig};
use stalefusion_dino::Criterion;
use stalefusion_fusion::ModalityDropout;

use crate::config::Stage;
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
    /// Further devices for data-parallel steps (empty: one device).
    replicas: Vec<Device>,
    backbone_lr_factor: f64,
    fingerprint: String,
    stage: Stage,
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
            replicas: Vec::new(),
            backbone_lr_factor,
            fingerprint,
            stage: Stage::Detector,
            failed_samples: 0,
        })
    }

    /// Trains `stage` (default: the whole detector).
    pub fn with_stage(mut self, stage: Stage) -> Self {
        self.stage = stage;
        self
    }

    /// Splits every step's batch over the model's device and `devices` (autodiff devices),
    /// see the [module docs](self).
    pub fn with_data_parallel(mut self, devices: Vec<Device>) -> Self {
        self.replicas = devices;
        self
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
        // One device is the one-chunk case (weight 1, no copies).
        let devices: Vec<Device> = std::iter::once(self.device.clone())
            .chain(self.replicas.iter().cloned())
            .collect();
        data_parallel_loss(
            model,
            &samples,
            &devices,
            &self.criterion,
            &self.dropout,
            info.seed_for(1),
            self.stage,
        )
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

/// The loss of `samples` split over `devices` (the first is the model's), see the
/// [module docs](self); `seed` drives dropout and denoising (mixed with the chunk index);
/// `stage` picks the detector's losses or the camera pre-training's.
pub fn data_parallel_loss(
    model: &Detector,
    samples: &[stalefusion_data::Sample],
    devices: &[Device],
    criterion: &Criterion,
    dropout: &ModalityDropout,
    seed: u64,
    stage: Stage,
) -> Result<StepLoss, TrainError> {
    let Some(home) = devices.first() else {
        return Err(TrainError::task("no device"));
    };
    let chunks = split_even(samples, devices.len());
    let objects = |s: &[stalefusion_data::Sample]| {
        s.iter()
            .flat_map(|x| x.targets.iter())
            .filter(|t| !t.ignore)
            .count()
            .max(1) as f64
    };
    let all = chunks.iter().map(|c| objects(c)).sum::<f64>();
    let mut total: Option<Tensor<1>> = None;
    let mut terms: Vec<(String, f32)> = Vec::new();
    for (i, (chunk, device)) in chunks.iter().zip(devices).enumerate() {
        let batch = to_tensors(chunk, device).map_err(|e| TrainError::task(e.to_string()))?;
        let replica;
        let m = if i == 0 {
            model
        } else {
            // `to_device` keeps the autodiff graph: the replica's gradients reach `model`.
            replica = model.clone().to_device(device);
            &replica
        };
        let chunk_seed = seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let losses = match stage {
            Stage::Detector => m.loss(&batch, criterion, dropout, chunk_seed),
            Stage::Camera => m.camera_loss(&batch),
        }
        .map_err(|e| TrainError::task(e.to_string()))?;
        let w = objects(chunk) / all;
        for (name, v) in losses.values().terms {
            match terms.iter_mut().find(|(n, _)| *n == name) {
                Some((_, acc)) => *acc += (w as f32) * v,
                None => terms.push((name, (w as f32) * v)),
            }
        }
        let part = losses.total.mul_scalar(w).to_device(home);
        total = Some(match total {
            Some(t) => t + part,
            None => part,
        });
    }
    let total = total.ok_or_else(|| TrainError::task("an empty batch"))?;
    Ok(StepLoss { total, terms })
}

/// `items` in `n` contiguous chunks whose sizes differ by at most one (the first ones larger).
pub fn split_even<T>(items: &[T], n: usize) -> Vec<&[T]> {
    let n = n.clamp(1, items.len().max(1));
    let (q, r) = (items.len() / n, items.len() % n);
    let mut out = Vec::with_capacity(n);
    let mut start = 0;
    for i in 0..n {
        let len = q + usize::from(i < r);
        out.push(&items[start..start + len]);
        start += len;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_are_contiguous_and_even() {
        let v: Vec<u32> = (0..7).collect();
        let c = split_even(&v, 3);
        assert_eq!(c, vec![&v[0..3], &v[3..5], &v[5..7]]);
        assert_eq!(split_even(&v[..1], 4), vec![&v[0..1]]);
        assert_eq!(split_even::<u32>(&[], 2).len(), 1);
    }
}
