//! Evaluation of a detector on named validation sets: each set assembles the validation logs
//! in its mode (and may drop a modality at inference), the detections are matched to the
//! ground truth, and precision / recall / F1 / AP come out per class.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::time::Instant;

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use stalefusion_data::{Dataset, Mode, Sample, SampleConfig, SampleKey, sample_seed, to_tensors};
use stalefusion_detector::{Detector, DetectorConfig};
use stalefusion_eval::{
    Diagnoser, Diagnosis, EvalResult, Evaluator, GroundTruth, MatchCriterion, best_f1_threshold,
};
use stalefusion_fusion::Modality;
use stalefusion_geom::range::{RANGE_BUCKETS, ground_range_m, range_bucket, range_label};
use stalefusion_geom::{Class, Detection};

use crate::config::EvalSet;
use crate::error::RunError;
use crate::policy::{Branch, Policy, consumed_staleness};

/// What to evaluate and how.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// The sets.
    pub sets: Vec<EvalSet>,
    /// The matching rule.
    pub criterion: MatchCriterion,
    /// Score threshold of precision, recall and F1 per class ([`Class::ALL`] order). The model
    /// itself keeps every detection of its top-K here, so AP covers all scores.
    pub score_thresholds: [f32; 3],
    /// At most this many samples per set: the synchronized keys of the validation logs,
    /// evenly spread, less those a set's mode cannot assemble.
    pub max_samples: usize,
    /// Samples per forward pass.
    pub batch_size: usize,
    /// The assembly config (its mode is replaced by each set's).
    pub sample: SampleConfig,
    /// Also evaluate each range bucket ([`stalefusion_geom::range`]) on its own: objects by
    /// their true distance, detections by their predicted one.
    pub by_range: bool,
}

/// The result of one set.
#[derive(Debug, Clone)]
pub struct SetResult {
    /// The set's name.
    pub set: String,
    /// Per-class metrics.
    pub result: EvalResult,
    /// Where the misses and false positives at the threshold come from.
    pub diagnosis: Diagnosis,
    /// With [`EvalOptions::by_range`]: per range bucket, its label (`0-20 m`) and metrics.
    pub by_range: Vec<(String, EvalResult)>,
    /// Per class ([`Class::ALL`] order): the score threshold of the best F1 over all scores
    /// and that F1 ([`best_f1_threshold`]); `None` without a true positive.
    pub best_f1: [Option<(f32, f64)>; 3],
    /// Samples evaluated.
    pub samples: usize,
    /// Samples that failed to assemble (damaged messages), left out.
    pub failed: usize,
    /// Selected keys this set's mode cannot assemble (e.g. a frame 100 ms older than the
    /// log's first), left out.
    pub unassembled: usize,
    /// With a policy: how many samples took each branch (`fresh`, `consume-stale-camera`,
    /// `drop-lidar`, ...), by name.
    pub branches: Vec<(String, usize)>,
    /// Per evaluated sample, how old the data its detections were made from are
    /// ([`consumed_staleness`]: the stalest modality kept after the set's and the policy's
    /// drops), seconds; samples with every modality dropped are left out.
    pub consumed_staleness_s: Vec<f64>,
    /// Wall time of the detector on this set (batching, forward pass, post-processing),
    /// seconds; divided by `samples`, the latency per frame at the eval batch size.
    pub detect_s: f64,
}

/// The seed of a key's assembly draws: a function of the key alone, so a frame is assembled
/// the same way whatever else is evaluated with it.
pub fn key_seed(key: SampleKey) -> u64 {
    sample_seed(
        u64::from(key.log),
        u64::from(key.sweep),
        usize::from(key.camera),
    )
}

/// The ground truth of a sample for evaluation.
pub fn ground_truth(sample: &Sample) -> Vec<GroundTruth> {
    sample
        .targets
        .iter()
        .map(|t| GroundTruth {
            class: t.class,
            box2: t.box2,
            box3: t.box3,
            ignore: t.ignore,
        })
        .collect()
}

/// `n` indices evenly spread over `0..len` (all of them when `len <= n`).
pub fn spread(len: usize, n: usize) -> Vec<usize> {
    if len <= n {
        return (0..len).collect();
    }
    (0..n).map(|i| i * len / n).collect()
}

/// Evaluates `model` (on a plain, non-autodiff device) on every set of `opts` over
/// `val_logs`; `progress(set, done, total)` is called after every batch.
pub fn evaluate(
    model: &Detector,
    cfg: &DetectorConfig,
    val_logs: &[PathBuf],
    opts: &EvalOptions,
    device: &Device,
    progress: &dyn Fn(&str, usize, usize),
) -> Result<Vec<SetResult>, RunError> {
    // The evaluated keys are a property of the validation logs alone, not of the set list: at
    // most `max_samples` of the synchronized keys, evenly spread. Each set evaluates those it
    // can assemble (a stale mode loses a few at the log edges), so rows of one table, and of
    // tables from different `--sets` lists, differ only in the staleness.
    let reference = Dataset::open(
        val_logs,
        SampleConfig {
            mode: Mode::Synchronized,
            ..opts.sample.clone()
        },
    )
    .map_err(|source| RunError::Dataset {
        what: "validation logs".into(),
        source,
    })?;
    let all = reference.keys();
    let keys: Vec<SampleKey> = spread(all.len(), opts.max_samples)
        .into_iter()
        .map(|i| all[i])
        .collect();
    let mut datasets = Vec::with_capacity(opts.sets.len());
    for set in &opts.sets {
        let sample_cfg = SampleConfig {
            mode: set.mode,
            reference: set.reference.unwrap_or(opts.sample.reference),
            ..opts.sample.clone()
        };
        let ds = Dataset::open(val_logs, sample_cfg).map_err(|source| RunError::Dataset {
            what: format!("set {}", set.name),
            source,
        })?;
        datasets.push(ds);
    }
    // The thresholds are the evaluation's: the model keeps its whole top-K.
    let mut unthresholded = cfg.clone();
    unthresholded.postprocess.score_threshold = 0.0;
    unthresholded.postprocess.class_score_thresholds.clear();
    let mut out = Vec::with_capacity(opts.sets.len());
    for (set, ds) in opts.sets.iter().zip(&datasets) {
        let run = SetRun {
            model,
            cfg: &unthresholded,
            set,
            ds,
            opts,
            device,
        };
        out.push(run.evaluate(&keys, progress)?);
    }
    Ok(out)
}

/// One set's evaluation over the evaluated keys it can assemble.
struct SetRun<'a> {
    model: &'a Detector,
    /// The model's config with its thresholds off.
    cfg: &'a DetectorConfig,
    set: &'a EvalSet,
    ds: &'a Dataset,
    opts: &'a EvalOptions,
    device: &'a Device,
}

impl SetRun<'_> {
    fn evaluate(
        &self,
        keys: &[SampleKey],
        progress: &dyn Fn(&str, usize, usize),
    ) -> Result<SetResult, RunError> {
        let opts = self.opts;
        let assemblable: HashSet<SampleKey> = self.ds.keys().iter().copied().collect();
        let set_keys: Vec<SampleKey> = keys
            .iter()
            .copied()
            .filter(|k| assemblable.contains(k))
            .collect();
        let mut evaluator = Evaluator::new(opts.criterion)?;
        let mut diagnoser = Diagnoser::new(opts.criterion, opts.score_thresholds);
        let mut ranges = Vec::new();
        if opts.by_range {
            for _ in 0..RANGE_BUCKETS {
                ranges.push(Evaluator::new(opts.criterion)?);
            }
        }
        let mut failed = 0;
        let mut done = 0;
        let mut branches: BTreeMap<String, usize> = BTreeMap::new();
        let mut consumed = Vec::new();
        let mut detect_s = 0.0;
        for chunk in set_keys.chunks(opts.batch_size.max(1)) {
            let samples: Vec<Result<Sample, String>> = chunk
                .par_iter()
                .map(|&key| {
                    let mut rng = ChaCha8Rng::seed_from_u64(key_seed(key));
                    self.ds.sample(key, &mut rng).map_err(|e| e.to_string())
                })
                .collect();
            let samples: Vec<Sample> = samples
                .into_iter()
                .filter_map(|s| s.map_err(|_| failed += 1).ok())
                .collect();
            done += chunk.len();
            if samples.is_empty() {
                continue;
            }
            let started = Instant::now();
            let detections = self.detect(&samples, &mut branches, &mut consumed)?;
            detect_s += started.elapsed().as_secs_f64();
            for (sample, dets) in samples.iter().zip(&detections) {
                let gt = ground_truth(sample);
                evaluator.add_frame(dets, &gt);
                diagnoser.add_frame(dets, &gt);
                for (bucket, ev) in ranges.iter_mut().enumerate() {
                    add_in_bucket(ev, bucket, dets, &gt);
                }
            }
            progress(&self.set.name, done, set_keys.len());
        }
        Ok(SetResult {
            set: self.set.name.clone(),
            result: evaluator.finish_at(opts.score_thresholds),
            best_f1: Class::ALL.map(|c| best_f1_threshold(&evaluator.pr_curve(c))),
            diagnosis: diagnoser.finish(),
            by_range: ranges
                .iter()
                .enumerate()
                .map(|(b, ev)| (range_label(b), ev.finish_at(opts.score_thresholds)))
                .collect(),
            samples: evaluator.frames(),
            failed,
            unassembled: keys.len() - set_keys.len(),
            branches: branches.into_iter().collect(),
            consumed_staleness_s: consumed,
            detect_s,
        })
    }

    /// The detections of one batch: the set's dropped modalities for all, plus what the set's
    /// policy drops per sample (its branches counted into `branches`, the age of what each
    /// sample consumed pushed to `consumed`).
    fn detect(
        &self,
        samples: &[Sample],
        branches: &mut BTreeMap<String, usize>,
        consumed: &mut Vec<f64>,
    ) -> Result<Vec<Vec<Detection>>, RunError> {
        let set = self.set;
        match &set.policy {
            None => {
                consumed.extend(
                    samples
                        .iter()
                        .filter_map(|s| consumed_staleness(&s.meta.staleness, &set.drop)),
                );
                let batch = to_tensors(samples, self.device)?;
                Ok(self.model.detect(&batch, &set.drop, self.cfg)?)
            }
            Some(policy) => {
                let (dets, chosen) = detect_by_policy(
                    self.model,
                    samples,
                    &set.drop,
                    policy,
                    self.cfg,
                    self.device,
                )?;
                for (b, s) in chosen.into_iter().zip(samples) {
                    *branches.entry(b.name()).or_default() += 1;
                    let mut drop = set.drop.clone();
                    drop.extend(b.dropped());
                    consumed.extend(consumed_staleness(&s.meta.staleness, &drop));
                }
                Ok(dets)
            }
        }
    }
}

/// Adds the detections and ground truth of one frame whose centres lie in range `bucket`.
fn add_in_bucket(ev: &mut Evaluator, bucket: usize, dets: &[Detection], gt: &[GroundTruth]) {
    let in_bucket = |p| range_bucket(ground_range_m(p)) == bucket;
    let d: Vec<Detection> = dets
        .iter()
        .filter(|d| in_bucket(&d.box3.center))
        .copied()
        .collect();
    let g: Vec<GroundTruth> = gt
        .iter()
        .filter(|g| in_bucket(&g.box3.center))
        .copied()
        .collect();
    ev.add_frame(&d, &g);
}

/// Detects on `samples` with the modality `policy` drops for each sample dropped (on top of
/// `drop`): the samples are run in groups of the same dropped modalities. Returns the
/// detections in sample order and each sample's branch.
fn detect_by_policy(
    model: &Detector,
    samples: &[Sample],
    drop: &[Modality],
    policy: &Policy,
    cfg: &DetectorConfig,
    device: &Device,
) -> Result<(Vec<Vec<Detection>>, Vec<Branch>), RunError> {
    let chosen: Vec<Branch> = samples
        .iter()
        .map(|s| policy.decide(&s.meta.staleness))
        .collect();
    let mut groups: Vec<(Vec<Modality>, Vec<usize>)> = Vec::new();
    for (i, b) in chosen.iter().enumerate() {
        let mut d = drop.to_vec();
        if let Some(m) = b.dropped()
            && !d.contains(&m)
        {
            d.push(m);
        }
        match groups.iter_mut().find(|(g, _)| *g == d) {
            Some((_, members)) => members.push(i),
            None => groups.push((d, vec![i])),
        }
    }
    let mut out = vec![Vec::new(); samples.len()];
    for (d, members) in groups {
        let subset: Vec<Sample> = members.iter().map(|&i| samples[i].clone()).collect();
        let batch = to_tensors(&subset, device)?;
        for (i, dets) in members.into_iter().zip(model.detect(&batch, &d, cfg)?) {
            out[i] = dets;
        }
    }
    Ok((out, chosen))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_is_even_and_complete_when_small() {
        assert_eq!(spread(10, 4), vec![0, 2, 5, 7]);
        assert_eq!(spread(3, 4), vec![0, 1, 2]);
        assert!(spread(0, 4).is_empty());
    }
}
