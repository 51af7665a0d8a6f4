//! Accumulating matched frames into precision / recall / F1 at a score threshold and AP.
//!
//! Definitions (per class, over all frames; "undefined" ratios are 0):
//! - `tp`: detections with `score >= threshold` matched to a non-ignored ground-truth box;
//!   `fp`: those matched to nothing; detections matched to an ignored box count in neither.
//! - `n_gt`: non-ignored ground-truth boxes; `fn = n_gt - tp`.
//! - `precision = tp / (tp + fp)` (0 when there is no counted detection),
//!   `recall = tp / n_gt` (0 when `n_gt = 0`),
//!   `f1 = 2 p r / (p + r)` (0 when `p + r = 0`).
//! - `ap`: all-point interpolated average precision (VOC 2010+) over the detections of every
//!   score, independent of the threshold; see [`average_precision`].
//! - `f1_interval`: a 95 % percentile-bootstrap interval of F1 over frames (frames resampled
//!   with replacement, [`BOOTSTRAP_RESAMPLES`] times from a fixed seed), so a reader can tell
//!   a difference between rows from the sampling noise of the evaluated frames. Frames of one
//!   drive are correlated, so the interval is a lower bound of the real uncertainty.

use serde::{Deserialize, Serialize};
use stalefusion_config::seed::SplitMix64;
use stalefusion_geom::{Class, Detection};

use crate::criterion::MatchCriterion;
use crate::error::EvalError;
use crate::matching::{GroundTruth, Outcome, match_frame};
use crate::report::EvalRecord;

/// Accumulates frames matched under one criterion; [`Evaluator::finish`] turns them into
/// metrics at a score threshold (as often as wanted, for different thresholds).
///
/// Each frame is matched once, over all its detections in score order; the metrics at a
/// threshold count the detections at or above it, which equals re-matching only those.
#[derive(Debug, Clone)]
pub struct Evaluator {
    criterion: MatchCriterion,
    frames: usize,
    /// Non-ignored ground-truth boxes per class index.
    n_gt: [usize; 3],
    /// Per class index: `(score, is_tp, frame)` of every detection that is a TP or an FP.
    scored: [Vec<(f32, bool, u32)>; 3],
    /// Non-ignored ground-truth boxes per frame and class index (for the bootstrap).
    frame_gt: Vec<[u32; 3]>,
    /// Detections dropped because their score was NaN.
    nan_scores: usize,
}

/// Metrics of one class.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClassMetrics {
    /// The class.
    pub class: Class,
    /// `tp / (tp + fp)`, 0 when undefined.
    pub precision: f64,
    /// `tp / n_gt`, 0 when undefined.
    pub recall: f64,
    /// Harmonic mean of precision and recall, 0 when both are 0.
    pub f1: f64,
    /// All-point interpolated average precision over all scores, 0 when `n_gt = 0`.
    pub ap: f64,
    /// True positives at the threshold.
    pub tp: usize,
    /// False positives at the threshold.
    pub fp: usize,
    /// False negatives (missed non-ignored boxes) at the threshold.
    pub r#fn: usize,
    /// Non-ignored ground-truth boxes.
    pub n_gt: usize,
    /// Detections of this class with `score >= score_threshold` were counted.
    pub score_threshold: f32,
    /// 95 % bootstrap interval of `f1` over frames; `None` without ground truth.
    #[serde(default)]
    pub f1_interval: Option<[f64; 2]>,
}

/// Resamples of the F1 bootstrap.
pub const BOOTSTRAP_RESAMPLES: usize = 1000;
/// Seed of the F1 bootstrap: fixed, so the same frames give the same interval.
pub const BOOTSTRAP_SEED: u64 = 0x005e_edf1;

/// The result of an evaluation at one score threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// [`MatchCriterion::name`] of the criterion used.
    pub criterion: String,
    /// Number of frames evaluated.
    pub frames: usize,
    /// Detections dropped because their score was NaN.
    pub nan_scores: usize,
    /// One entry per class, in [`Class::ALL`] order.
    pub classes: Vec<ClassMetrics>,
}

impl EvalResult {
    /// The metrics of `class`.
    pub fn class(&self, class: Class) -> &ClassMetrics {
        &self.classes[class.index()]
    }

    /// One record per class (in [`Class::ALL`] order) for the result files and the table.
    pub fn records(&self, set: &str, model: &str) -> Vec<EvalRecord> {
        self.classes
            .iter()
            .map(|m| EvalRecord {
                set: set.to_string(),
                model: model.to_string(),
                class: m.class,
                precision: m.precision,
                recall: m.recall,
                f1: m.f1,
                ap: m.ap,
                tp: m.tp,
                fp: m.fp,
                r#fn: m.r#fn,
                n_gt: m.n_gt,
                f1_lo: m.f1_interval.map(|i| i[0]),
                f1_hi: m.f1_interval.map(|i| i[1]),
                score_threshold: m.score_threshold,
                criterion: self.criterion.clone(),
            })
            .collect()
    }
}

/// One point of a precision-recall curve: the counts when every detection with
/// `score >= score` is kept.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrPoint {
    /// The threshold (a score that occurs among the detections).
    pub score: f32,
    /// True positives at this threshold.
    pub tp: usize,
    /// False positives at this threshold.
    pub fp: usize,
    /// Precision at this threshold.
    pub precision: f64,
    /// Recall at this threshold (0 when there is no ground truth).
    pub recall: f64,
}

impl Evaluator {
    /// An empty evaluator; fails when the criterion's values cannot work.
    pub fn new(criterion: MatchCriterion) -> Result<Self, EvalError> {
        criterion.validate()?;
        Ok(Self {
            criterion,
            frames: 0,
            n_gt: [0; 3],
            scored: Default::default(),
            frame_gt: Vec::new(),
            nan_scores: 0,
        })
    }

    /// The criterion frames are matched with.
    pub fn criterion(&self) -> &MatchCriterion {
        &self.criterion
    }

    /// Number of frames added.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Matches one frame (one camera image) and accumulates it. Detections with a NaN score
    /// are dropped (and counted in [`EvalResult::nan_scores`]).
    pub fn add_frame(&mut self, detections: &[Detection], ground_truth: &[GroundTruth]) {
        let kept: Vec<Detection> = detections
            .iter()
            .filter(|d| !d.score.is_nan())
            .copied()
            .collect();
        self.nan_scores += detections.len() - kept.len();
        let m = match_frame(&self.criterion, &kept, ground_truth);
        for &i in &m.order {
            let is_tp = match m.outcomes[i] {
                Outcome::TruePositive { .. } => true,
                Outcome::FalsePositive => false,
                Outcome::Ignored { .. } => continue,
            };
            let frame = self.frames as u32;
            self.scored[kept[i].class.index()].push((kept[i].score, is_tp, frame));
        }
        let mut gt = [0u32; 3];
        for g in ground_truth.iter().filter(|g| !g.ignore) {
            self.n_gt[g.class.index()] += 1;
            gt[g.class.index()] += 1;
        }
        self.frame_gt.push(gt);
        self.frames += 1;
    }

    /// Metrics per class counting the detections with `score >= score_threshold`.
    pub fn finish(&self, score_threshold: f32) -> EvalResult {
        self.finish_at([score_threshold; 3])
    }

    /// Metrics per class counting the detections of class index `k` with
    /// `score >= thresholds[k]` (the order of [`Class::ALL`]).
    pub fn finish_at(&self, thresholds: [f32; 3]) -> EvalResult {
        let classes = Class::ALL
            .into_iter()
            .map(|class| {
                let k = class.index();
                let score_threshold = thresholds[k];
                let n_gt = self.n_gt[k];
                let (mut tp, mut fp) = (0, 0);
                let kept = self.scored[k]
                    .iter()
                    .filter(|(s, ..)| *s >= score_threshold);
                for &(_, is_tp, _) in kept {
                    if is_tp {
                        tp += 1;
                    } else {
                        fp += 1;
                    }
                }
                let precision = ratio(tp, tp + fp);
                let recall = ratio(tp, n_gt);
                ClassMetrics {
                    class,
                    precision,
                    recall,
                    f1: f1(precision, recall),
                    ap: average_precision(&self.pr_curve(class)),
                    tp,
                    fp,
                    r#fn: n_gt - tp,
                    n_gt,
                    score_threshold,
                    f1_interval: (n_gt > 0).then(|| self.f1_interval(k, score_threshold)),
                }
            })
            .collect();
        EvalResult {
            criterion: self.criterion.name(),
            frames: self.frames,
            nan_scores: self.nan_scores,
            classes,
        }
    }

    /// The 95 % percentile-bootstrap interval of class `k`'s F1 at `score_threshold`: the
    /// frames are resampled with replacement [`BOOTSTRAP_RESAMPLES`] times and the 2.5 % and
    /// 97.5 % quantiles (nearest rank) of the resampled F1 are returned.
    fn f1_interval(&self, k: usize, score_threshold: f32) -> [f64; 2] {
        let n = self.frames;
        // Per frame: (tp, fp, n_gt) of class k at the threshold.
        let mut counts = vec![(0u32, 0u32, 0u32); n];
        for (c, gt) in counts.iter_mut().zip(&self.frame_gt) {
            c.2 = gt[k];
        }
        for &(score, is_tp, frame) in &self.scored[k] {
            if score >= score_threshold {
                let c = &mut counts[frame as usize];
                if is_tp {
                    c.0 += 1;
                } else {
                    c.1 += 1;
                }
            }
        }
        let mut rng = SplitMix64::new(BOOTSTRAP_SEED ^ k as u64);
        let mut f1s: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
            .map(|_| {
                let (mut tp, mut fp, mut gt) = (0usize, 0usize, 0usize);
                for _ in 0..n {
                    let c = counts[rng.below(n)];
                    tp += c.0 as usize;
                    fp += c.1 as usize;
                    gt += c.2 as usize;
                }
                f1(ratio(tp, tp + fp), ratio(tp, gt))
            })
            .collect();
        f1s.sort_by(f64::total_cmp);
        let at = |q: f64| f1s[((f1s.len() - 1) as f64 * q).round() as usize];
        [at(0.025), at(0.975)]
    }

    /// The precision-recall curve of `class` over all frames: one point per distinct score,
    /// by descending score (so ascending recall); tied scores enter together.
    pub fn pr_curve(&self, class: Class) -> Vec<PrPoint> {
        let k = class.index();
        let mut all = self.scored[k].clone();
        all.sort_by(|a, b| b.0.total_cmp(&a.0));
        let n_gt = self.n_gt[k];
        let (mut tp, mut fp) = (0, 0);
        let mut curve = Vec::new();
        for (i, &(score, is_tp, _)) in all.iter().enumerate() {
            if is_tp {
                tp += 1;
            } else {
                fp += 1;
            }
            // Close a point after the last detection of each score (`==`, so 0.0 and -0.0,
            // which every threshold treats alike, stay in one point).
            if all.get(i + 1).is_none_or(|next| next.0 != score) {
                curve.push(PrPoint {
                    score,
                    tp,
                    fp,
                    precision: ratio(tp, tp + fp),
                    recall: ratio(tp, n_gt),
                });
            }
        }
        curve
    }
}

/// The threshold of the best F1 of a precision-recall curve (descending scores, as
/// [`Evaluator::pr_curve`] returns it) and that F1: halfway between the score of the best
/// point and the next lower score (so a detection scored like the last one kept is kept on
/// new data too), or that score itself at the curve's end. Of equal F1 the higher threshold
/// wins (fewer detections). `None` without a detection or when F1 is 0 everywhere.
pub fn best_f1_threshold(curve: &[PrPoint]) -> Option<(f32, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (i, p) in curve.iter().enumerate() {
        let f = f1(p.precision, p.recall);
        if f > 0.0 && best.is_none_or(|(_, b)| f > b) {
            best = Some((i, f));
        }
    }
    let (i, f) = best?;
    let at = curve[i].score;
    let threshold = match curve.get(i + 1) {
        Some(next) => 0.5 * (at + next.score),
        None => at,
    };
    Some((threshold, f))
}

/// All-point interpolated average precision (PASCAL VOC 2010 and later) of a curve given by
/// ascending recall (as [`Evaluator::pr_curve`] returns it):
/// `AP = Σ_k (r_k − r_{k−1}) · max_{j ≥ k} p_j` with `r_0 = 0`, i.e. the area under the
/// precision envelope (precision made non-increasing in recall from the right). Recall beyond
/// the last point contributes 0. An empty curve (no detections) or no ground truth gives 0.
pub fn average_precision(curve: &[PrPoint]) -> f64 {
    let mut envelope = 0.0_f64;
    let mut ap = 0.0;
    for k in (0..curve.len()).rev() {
        envelope = envelope.max(curve[k].precision);
        let prev = if k == 0 { 0.0 } else { curve[k - 1].recall };
        ap += (curve[k].recall - prev) * envelope;
    }
    ap
}

/// `num / den`, 0 when `den = 0`.
fn ratio(num: usize, den: usize) -> f64 {
    if den == 0 {
        0.0
    } else {
        num as f64 / den as f64
    }
}

/// `2 p r / (p + r)`, 0 when `p + r = 0`.
fn f1(p: f64, r: f64) -> f64 {
    if p + r > 0.0 {
        2.0 * p * r / (p + r)
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::tests::{det, gt};

    fn eval() -> Evaluator {
        Evaluator::new(MatchCriterion::bev_center()).unwrap()
    }

    const EPS: f64 = 1e-12;

    #[test]
    fn perfect_detections_give_ones() {
        let mut e = eval();
        for f in 0..3 {
            let z = 10.0 + f as f64;
            let gts = [
                gt(Class::Car, 0.0, z),
                gt(Class::Cyc, 4.0, z),
                gt(Class::Ped, -4.0, z),
            ];
            let dets = [
                det(Class::Car, 0.9, 0.0, z),
                det(Class::Cyc, 0.8, 4.0, z),
                det(Class::Ped, 0.7, -4.0, z),
            ];
            e.add_frame(&dets, &gts);
        }
        let r = e.finish(0.5);
        assert_eq!(r.frames, 3);
        for m in &r.classes {
            assert_eq!((m.tp, m.fp, m.r#fn, m.n_gt), (3, 0, 0, 3), "{:?}", m.class);
            assert_eq!((m.precision, m.recall, m.f1, m.ap), (1.0, 1.0, 1.0, 1.0));
        }
        // Above every score nothing is counted: P, R and F1 are 0 (undefined), AP unchanged.
        let r = e.finish(0.95);
        for m in &r.classes {
            assert_eq!((m.tp, m.fp, m.r#fn), (0, 0, 3));
            assert_eq!((m.precision, m.recall, m.f1, m.ap), (0.0, 0.0, 0.0, 1.0));
        }
    }

    /// `n` frames cycling through four kinds: a hit, a miss, a hit with a false positive,
    /// and a hit plus a missed second car.
    fn mixed_frames(n: usize) -> Evaluator {
        let mut e = eval();
        for f in 0..n {
            let z = 10.0 + (f % 7) as f64;
            match f % 4 {
                0 => e.add_frame(&[det(Class::Car, 0.9, 0.0, z)], &[gt(Class::Car, 0.0, z)]),
                1 => e.add_frame(&[], &[gt(Class::Car, 0.0, z)]),
                2 => e.add_frame(
                    &[det(Class::Car, 0.9, 0.0, z), det(Class::Car, 0.8, 8.0, z)],
                    &[gt(Class::Car, 0.0, z)],
                ),
                _ => e.add_frame(
                    &[det(Class::Car, 0.9, 0.0, z)],
                    &[gt(Class::Car, 0.0, z), gt(Class::Car, -8.0, z)],
                ),
            }
        }
        e
    }

    #[test]
    fn f1_interval_brackets_f1_and_shrinks_with_more_frames() {
        let small = mixed_frames(40).finish(0.5);
        let car = small.class(Class::Car);
        // 30 TP, 10 FP, 20 FN: P = 0.75, R = 0.6.
        assert_eq!((car.tp, car.fp, car.r#fn), (30, 10, 20));
        let [lo, hi] = car.f1_interval.expect("an interval with ground truth");
        assert!(lo < car.f1 && car.f1 < hi, "{lo} {} {hi}", car.f1);
        // Sixteen times the frames: the interval narrows about four-fold (1/sqrt(n)).
        let big = mixed_frames(640).finish(0.5);
        let big_car = big.class(Class::Car);
        assert!((big_car.f1 - car.f1).abs() < EPS);
        let [blo, bhi] = big_car.f1_interval.expect("interval");
        let ratio = (hi - lo) / (bhi - blo);
        assert!((2.8..5.5).contains(&ratio), "width ratio {ratio}");
        // The same frames give the same interval; a class without objects has none.
        assert_eq!(
            mixed_frames(40).finish(0.5).class(Class::Car).f1_interval,
            car.f1_interval
        );
        assert_eq!(small.class(Class::Ped).f1_interval, None);
    }

    #[test]
    fn f1_interval_of_identical_frames_is_a_point() {
        let mut e = eval();
        for _ in 0..20 {
            e.add_frame(
                &[
                    det(Class::Car, 0.9, 0.0, 10.0),
                    det(Class::Car, 0.7, 8.0, 10.0),
                ],
                &[gt(Class::Car, 0.0, 10.0), gt(Class::Car, -8.0, 10.0)],
            );
        }
        let car = *e.finish(0.5).class(Class::Car);
        let [lo, hi] = car.f1_interval.expect("interval");
        assert!((car.f1 - 0.5).abs() < EPS);
        assert!(
            (lo - 0.5).abs() < EPS && (hi - 0.5).abs() < EPS,
            "{lo} {hi}"
        );
    }

    #[test]
    fn empty_evaluation_is_all_zero() {
        let r = eval().finish(0.0);
        for m in &r.classes {
            assert_eq!((m.precision, m.recall, m.f1, m.ap), (0.0, 0.0, 0.0, 0.0));
            assert_eq!((m.tp, m.fp, m.r#fn, m.n_gt), (0, 0, 0, 0));
        }
        // Detections but no ground truth: all FP, precision 0, recall and AP 0.
        let mut e = eval();
        e.add_frame(&[det(Class::Ped, 0.5, 0.0, 10.0)], &[]);
        let m = *e.finish(0.0).class(Class::Ped);
        assert_eq!((m.tp, m.fp, m.n_gt, m.ap), (0, 1, 0, 0.0));
    }

    #[test]
    fn wrong_class_counts_fp_and_fn() {
        let mut e = eval();
        e.add_frame(
            &[det(Class::Cyc, 0.9, 0.0, 10.0)],
            &[gt(Class::Car, 0.0, 10.0)],
        );
        let r = e.finish(0.5);
        let car = r.class(Class::Car);
        let cyc = r.class(Class::Cyc);
        assert_eq!((car.tp, car.fp, car.r#fn, car.n_gt), (0, 0, 1, 1));
        assert_eq!((cyc.tp, cyc.fp, cyc.r#fn, cyc.n_gt), (0, 1, 0, 0));
        assert_eq!((car.precision, car.recall, car.f1), (0.0, 0.0, 0.0));
    }

    #[test]
    fn duplicate_detection_is_one_tp_one_fp() {
        let mut e = eval();
        e.add_frame(
            &[
                det(Class::Car, 0.6, 0.0, 10.0),
                det(Class::Car, 0.8, 0.3, 10.0),
            ],
            &[gt(Class::Car, 0.0, 10.0)],
        );
        let car = *e.finish(0.0).class(Class::Car);
        assert_eq!((car.tp, car.fp, car.r#fn), (1, 1, 0));
        assert!((car.precision - 0.5).abs() < EPS);
        assert!((car.f1 - 2.0 / 3.0).abs() < EPS);
        // The 0.8 detection is the TP: at a threshold of 0.7 only it remains, P = R = 1.
        let car = *e.finish(0.7).class(Class::Car);
        assert_eq!(
            (car.tp, car.fp, car.precision, car.recall),
            (1, 0, 1.0, 1.0)
        );
    }

    #[test]
    fn ignored_gt_changes_nothing() {
        let base_dets = [det(Class::Ped, 0.8, 0.0, 10.0)];
        let base_gts = [gt(Class::Ped, 0.0, 10.0), gt(Class::Ped, 6.0, 10.0)];
        let mut a = eval();
        a.add_frame(&base_dets, &base_gts);
        // Same frame plus an ignored GT with a detection on it, and an unmatched ignored GT.
        let mut dets = base_dets.to_vec();
        dets.push(det(Class::Ped, 0.95, -6.0, 10.0));
        let mut gts = base_gts.to_vec();
        gts.push(gt(Class::Ped, -6.0, 10.0).ignored());
        gts.push(gt(Class::Ped, 12.0, 10.0).ignored());
        let mut b = eval();
        b.add_frame(&dets, &gts);
        let (ra, rb) = (a.finish(0.5), b.finish(0.5));
        assert_eq!(ra.classes, rb.classes);
        let ped = rb.class(Class::Ped);
        assert_eq!((ped.tp, ped.fp, ped.r#fn, ped.n_gt), (1, 0, 1, 2));
    }

    #[test]
    fn hand_computed_example() {
        // Car, over two frames, n_gt = 4 (one never found). One more detection (0.95) sits
        // on an ignored GT and counts nowhere. Counted detections by score:
        //
        //   score  outcome  TP FP  precision  recall  envelope (max precision to the right)
        //   0.9    TP        1  0  1/1 = 1    0.25    1
        //   0.8    FP        1  1  1/2        0.25    0.6
        //   0.7    FP        1  2  1/3        0.25    0.6
        //   0.6    TP        2  2  2/4 = 0.5  0.50    0.6
        //   0.5    TP        3  2  3/5 = 0.6  0.75    0.6
        //
        // AP = Σ Δrecall · envelope = 0.25·1 + 0.25·0.6 + 0.25·0.6 = 0.55
        // (without the envelope it would be 0.25 + 0.25·0.5 + 0.25·0.6 = 0.525).
        let mut e = eval();
        e.add_frame(
            &[
                det(Class::Car, 0.9, 0.0, 10.0),
                det(Class::Car, 0.8, 30.0, 10.0),
            ],
            &[gt(Class::Car, 0.0, 10.0), gt(Class::Car, 0.0, 20.0)],
        );
        e.add_frame(
            &[
                det(Class::Car, 0.7, 30.0, 10.0),
                det(Class::Car, 0.6, 0.0, 10.0),
                det(Class::Car, 0.5, 5.0, 10.0),
                det(Class::Car, 0.95, -10.0, 10.0),
            ],
            &[
                gt(Class::Car, 0.0, 10.0),
                gt(Class::Car, 5.0, 10.0),
                gt(Class::Car, -10.0, 10.0).ignored(),
            ],
        );
        let curve = e.pr_curve(Class::Car);
        let scores: Vec<f32> = curve.iter().map(|p| p.score).collect();
        assert_eq!(scores, vec![0.9, 0.8, 0.7, 0.6, 0.5]);
        let car = *e.finish(0.0).class(Class::Car);
        assert!((car.ap - 0.55).abs() < EPS, "AP {}", car.ap);
        assert_eq!((car.tp, car.fp, car.r#fn, car.n_gt), (3, 2, 1, 4));
        // At 0.65: 0.9 TP, 0.8 FP, 0.7 FP → P = 1/3, R = 1/4, F1 = 2·(1/12)/(7/12) = 2/7.
        let car = *e.finish(0.65).class(Class::Car);
        assert_eq!((car.tp, car.fp, car.r#fn), (1, 2, 3));
        assert!((car.precision - 1.0 / 3.0).abs() < EPS);
        assert!((car.recall - 0.25).abs() < EPS);
        assert!((car.f1 - 2.0 / 7.0).abs() < EPS);
        assert!((car.ap - 0.55).abs() < EPS);
    }

    #[test]
    fn tied_scores_enter_the_curve_together() {
        // Two detections at 0.5 (one TP, one FP) and n_gt = 2: a single curve point
        // (P = 0.5, R = 0.5) whatever their order, AP = 0.5 · 0.5 = 0.25.
        for flip in [false, true] {
            let mut dets = vec![
                det(Class::Cyc, 0.5, 0.0, 10.0),
                det(Class::Cyc, 0.5, 20.0, 10.0),
            ];
            if flip {
                dets.reverse();
            }
            let mut e = eval();
            e.add_frame(
                &dets,
                &[gt(Class::Cyc, 0.0, 10.0), gt(Class::Cyc, 0.0, 30.0)],
            );
            let curve = e.pr_curve(Class::Cyc);
            assert_eq!(curve.len(), 1);
            assert_eq!((curve[0].tp, curve[0].fp), (1, 1));
            assert!((e.finish(0.5).class(Class::Cyc).ap - 0.25).abs() < EPS);
        }
    }

    #[test]
    fn best_f1_threshold_and_per_class_thresholds() {
        // Car: scores 0.9 TP, 0.8 TP, 0.6 FP, 0.5 FP, 0.45 FP, 0.4 TP of 4 objects in one
        // frame. F1 by cut: 0.9 -> 2/5, 0.8 -> 2/3, 0.6 -> 4/7, 0.5 -> 1/2, 0.45 -> 4/9,
        // 0.4 -> 3/5.
        let mut e = eval();
        let gts: Vec<GroundTruth> = (0..4)
            .map(|i| gt(Class::Car, 0.0, 10.0 * (i + 1) as f64))
            .collect();
        let dets = [
            det(Class::Car, 0.9, 0.0, 10.0),
            det(Class::Car, 0.8, 0.0, 20.0),
            det(Class::Car, 0.6, 20.0, 50.0),
            det(Class::Car, 0.5, -20.0, 50.0),
            det(Class::Car, 0.45, -40.0, 50.0),
            det(Class::Car, 0.4, 0.0, 30.0),
            det(Class::Ped, 0.2, 0.0, 10.0),
        ];
        e.add_frame(&dets, &gts);
        let (t, f) = best_f1_threshold(&e.pr_curve(Class::Car)).expect("car");
        assert!((t - 0.7).abs() < 1e-6, "threshold {t}");
        assert!((f - 2.0 / 3.0).abs() < EPS, "F1 {f}");
        // The chosen threshold reproduces that F1; another class keeps its own threshold.
        let r = e.finish_at([t, 0.3, 0.1]);
        let car = r.class(Class::Car);
        assert_eq!((car.tp, car.fp, car.score_threshold), (2, 0, t));
        let ped = r.class(Class::Ped);
        assert_eq!((ped.fp, ped.score_threshold), (1, 0.1));
        assert_eq!(r.records("s", "m")[0].score_threshold, t);
        // No TP anywhere (Ped) or no detection (Cyc): no threshold.
        assert!(best_f1_threshold(&e.pr_curve(Class::Ped)).is_none());
        assert!(best_f1_threshold(&e.pr_curve(Class::Cyc)).is_none());
        // The best point is the curve's last: its own score.
        let mut e = eval();
        e.add_frame(&[det(Class::Car, 0.4, 0.0, 10.0)], &gts[..1]);
        assert_eq!(best_f1_threshold(&e.pr_curve(Class::Car)), Some((0.4, 1.0)));
    }

    #[test]
    fn nan_scores_are_dropped_and_counted() {
        let mut e = eval();
        e.add_frame(
            &[det(Class::Car, f32::NAN, 0.0, 10.0)],
            &[gt(Class::Car, 0.0, 10.0)],
        );
        let r = e.finish(f32::NEG_INFINITY);
        assert_eq!(r.nan_scores, 1);
        let car = r.class(Class::Car);
        assert_eq!((car.tp, car.fp, car.r#fn), (0, 0, 1));
    }

    #[test]
    fn invalid_criterion_is_an_error() {
        assert!(Evaluator::new(MatchCriterion::Iou2d { threshold: 0.0 }).is_err());
    }

    #[test]
    fn records_carry_set_model_threshold_and_criterion() {
        let mut e = Evaluator::new(MatchCriterion::iou2d()).unwrap();
        e.add_frame(
            &[det(Class::Ped, 0.9, 0.0, 10.0)],
            &[gt(Class::Ped, 0.0, 10.0)],
        );
        let recs = e.finish(0.3).records("synchronized", "baseline");
        assert_eq!(recs.len(), 3);
        let classes: Vec<Class> = recs.iter().map(|r| r.class).collect();
        assert_eq!(classes, Class::ALL.to_vec());
        let ped = &recs[2];
        assert_eq!(
            (ped.set.as_str(), ped.model.as_str()),
            ("synchronized", "baseline")
        );
        assert_eq!((ped.tp, ped.f1, ped.score_threshold), (1, 1.0, 0.3));
        assert_eq!(ped.criterion, "iou2d(0.5)");
    }

    #[test]
    fn worked_example_of_the_docs() {
        // docs/evaluation.md, "A worked example".
        let mut e = eval();
        e.add_frame(
            &[
                det(Class::Car, 0.9, 0.5, 10.4),
                det(Class::Car, 0.8, 0.2, 9.8),
                det(Class::Ped, 0.7, 1.3, 8.2),
                det(Class::Car, 0.4, 4.0, 21.5),
            ],
            &[
                gt(Class::Car, 0.0, 10.0),
                gt(Class::Car, 4.0, 20.0),
                gt(Class::Ped, 1.0, 8.0).ignored(),
            ],
        );
        let r = e.finish(0.5);
        let car = r.class(Class::Car);
        assert_eq!((car.tp, car.fp, car.r#fn, car.n_gt), (1, 1, 1, 2));
        assert_eq!((car.precision, car.recall, car.f1), (0.5, 0.5, 0.5));
        assert!((car.ap - 5.0 / 6.0).abs() < EPS, "AP {}", car.ap);
        let ped = r.class(Class::Ped);
        assert_eq!((ped.tp, ped.fp, ped.r#fn, ped.n_gt), (0, 0, 0, 0));
        let car = *e.finish(0.3).class(Class::Car);
        assert_eq!((car.tp, car.fp, car.r#fn), (2, 1, 0));
        assert!((car.precision - 2.0 / 3.0).abs() < EPS);
        assert!((car.f1 - 0.8).abs() < EPS);
    }
}
