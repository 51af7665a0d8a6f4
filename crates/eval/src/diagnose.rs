//! Where a detector's misses and false positives come from: each missed object and each false
//! positive at a score threshold gets one cause, and the detections that are right in 2D give
//! the depth and lateral errors of the 3D centre.
//!
//! The causes are tried in the order of [`MissCause`] and [`FpCause`] (the first that applies
//! wins), so the counts add up to the misses and false positives of [`crate::Evaluator`] under
//! the same criterion and threshold. "Found in 2D" means a same-class detection at or above the
//! threshold with 2D IoU ≥ [`FOUND_IOU`]. Its centre error is split in the camera's ground plane
//! (x, z) into the component along the line of sight to the object (depth) and the one across
//! it (lateral); the larger one names the cause.

use serde::{Deserialize, Serialize};
use stalefusion_geom::range::{RANGE_BUCKETS, ground_range_m, range_bucket, range_label};
use stalefusion_geom::{Class, Detection};

use crate::criterion::MatchCriterion;
use crate::matching::{GroundTruth, Outcome, match_frame};

/// The 2D IoU at which a detection counts as finding an object in the image.
pub const FOUND_IOU: f64 = 0.5;
/// The 2D IoU below which a detection does not overlap an object at all.
pub const OVERLAP_IOU: f64 = 0.1;
/// Why a non-ignored object was not matched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissCause {
    /// A same-class detection satisfies the criterion but was matched to another object first.
    Taken,
    /// Found in 2D, but the 3D centre is off mostly along the line of sight.
    Depth,
    /// Found in 2D, but the 3D centre is off mostly across the line of sight.
    Lateral,
    /// A detection of another class finds it (in 2D or under the criterion).
    Class,
    /// A same-class detection below the threshold satisfies the criterion.
    Score,
    /// A same-class detection overlaps it in 2D, but loosely (IoU in [0.1, 0.5)).
    Box2d,
    /// No detection near it.
    Nothing,
}

/// Why a detection at or above the threshold is a false positive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FpCause {
    /// It satisfies the criterion with a same-class object another detection already took.
    Duplicate,
    /// It finds a same-class object in 2D, but its centre is off mostly in depth.
    Depth,
    /// Likewise, mostly across the line of sight.
    Lateral,
    /// It finds an object of another class (in 2D or under the criterion).
    Class,
    /// It overlaps a same-class object loosely in 2D.
    Box2d,
    /// It overlaps no object.
    Background,
}

impl MissCause {
    /// Every cause, in the order they are tried.
    pub const ALL: [MissCause; 7] = [
        Self::Taken,
        Self::Depth,
        Self::Lateral,
        Self::Class,
        Self::Score,
        Self::Box2d,
        Self::Nothing,
    ];

    /// The name in tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Self::Taken => "taken",
            Self::Depth => "depth",
            Self::Lateral => "lateral",
            Self::Class => "class",
            Self::Score => "score",
            Self::Box2d => "box2d",
            Self::Nothing => "nothing",
        }
    }
}

impl FpCause {
    /// Every cause, in the order they are tried.
    pub const ALL: [FpCause; 6] = [
        Self::Duplicate,
        Self::Depth,
        Self::Lateral,
        Self::Class,
        Self::Box2d,
        Self::Background,
    ];

    /// The name in tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Self::Duplicate => "duplicate",
            Self::Depth => "depth",
            Self::Lateral => "lateral",
            Self::Class => "class",
            Self::Box2d => "box2d",
            Self::Background => "background",
        }
    }
}

/// A centre error split along (depth) and across (lateral) the line of sight, metres; depth is
/// positive when the detection is farther than the object.
pub fn depth_lateral_error(det: &Detection, gt: &GroundTruth) -> (f64, f64) {
    let (gx, gz) = (gt.box3.center.x, gt.box3.center.z);
    let (dx, dz) = (det.box3.center.x - gx, det.box3.center.z - gz);
    let r = gx.hypot(gz);
    if r == 0.0 {
        return (dz, dx);
    }
    let (ux, uz) = (gx / r, gz / r);
    (dx * ux + dz * uz, dx * uz - dz * ux)
}

/// Ground-plane distance of an object from the camera, metres.
pub fn range_m(gt: &GroundTruth) -> f64 {
    ground_range_m(&gt.box3.center)
}

/// Objects and true positives of one range bucket.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangeRow {
    /// The bucket, e.g. `20-40 m`.
    pub range: String,
    /// Non-ignored objects.
    pub n_gt: usize,
    /// Of them, matched.
    pub tp: usize,
}

/// Median and 90th percentile of a list of non-negative errors (0 when empty).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// Values.
    pub n: usize,
    /// Median.
    pub median: f64,
    /// 90th percentile (nearest rank).
    pub p90: f64,
}

impl Spread {
    fn of(mut values: Vec<f64>) -> Self {
        values.sort_by(f64::total_cmp);
        let at = |q: f64| {
            if values.is_empty() {
                0.0
            } else {
                values[((values.len() - 1) as f64 * q).round() as usize]
            }
        };
        Self {
            n: values.len(),
            median: at(0.5),
            p90: at(0.9),
        }
    }
}

/// The decomposition of one class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassDiagnosis {
    /// The class.
    pub class: Class,
    /// Non-ignored objects.
    pub n_gt: usize,
    /// Matched objects.
    pub tp: usize,
    /// Misses per cause, in [`MissCause::ALL`] order.
    pub misses: Vec<(MissCause, usize)>,
    /// False positives per cause, in [`FpCause::ALL`] order.
    pub false_positives: Vec<(FpCause, usize)>,
    /// Objects found in 2D (best same-class detection at IoU ≥ 0.5).
    pub found_2d: usize,
    /// Of them, those whose best 2D detection also satisfies the criterion.
    pub found_2d_and_3d: usize,
    /// |depth error| of the found-in-2D pairs, metres.
    pub depth_error_m: Spread,
    /// |depth error| / range of the same pairs.
    pub depth_error_rel: Spread,
    /// |lateral error| of the same pairs, metres.
    pub lateral_error_m: Spread,
    /// Signed mean depth error of the same pairs, metres (positive: detections too far).
    pub depth_bias_m: f64,
    /// Objects and true positives per range bucket.
    pub by_range: Vec<RangeRow>,
}

impl ClassDiagnosis {
    /// The number of misses with this cause.
    pub fn misses_of(&self, cause: MissCause) -> usize {
        self.misses
            .iter()
            .find(|(c, _)| *c == cause)
            .map_or(0, |(_, n)| *n)
    }

    /// The number of false positives with this cause.
    pub fn false_positives_of(&self, cause: FpCause) -> usize {
        self.false_positives
            .iter()
            .find(|(c, _)| *c == cause)
            .map_or(0, |(_, n)| *n)
    }
}

/// The decomposition of one evaluated set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnosis {
    /// The criterion's name.
    pub criterion: String,
    /// The score threshold per class, in [`Class::ALL`] order.
    pub score_thresholds: [f32; 3],
    /// Frames.
    pub frames: usize,
    /// Per class, in [`Class::ALL`] order.
    pub classes: Vec<ClassDiagnosis>,
}

impl Diagnosis {
    /// The decomposition of `class`.
    pub fn class(&self, class: Class) -> &ClassDiagnosis {
        &self.classes[class.index()]
    }
}

#[derive(Debug, Clone, Default)]
struct Accum {
    n_gt: usize,
    tp: usize,
    misses: [usize; MissCause::ALL.len()],
    fps: [usize; FpCause::ALL.len()],
    found_2d: usize,
    found_2d_and_3d: usize,
    depth: Vec<f64>,
    depth_rel: Vec<f64>,
    lateral: Vec<f64>,
    depth_signed: f64,
    range_gt: [usize; RANGE_BUCKETS],
    range_tp: [usize; RANGE_BUCKETS],
}

/// Accumulates frames into a [`Diagnosis`] at one criterion and score threshold.
#[derive(Debug, Clone)]
pub struct Diagnoser {
    criterion: MatchCriterion,
    score_thresholds: [f32; 3],
    frames: usize,
    classes: [Accum; 3],
}

/// The best (highest-IoU) detection among `candidates` for `gt` with IoU ≥ `min_iou`.
fn best_iou<'a>(
    detections: &[Detection],
    candidates: impl Iterator<Item = &'a usize>,
    gt: &GroundTruth,
    min_iou: f64,
) -> Option<usize> {
    let mut best: Option<(f64, usize)> = None;
    for &i in candidates {
        let iou = detections[i].box2.iou(&gt.box2);
        if iou >= min_iou && best.is_none_or(|(b, _)| iou > b) {
            best = Some((iou, i));
        }
    }
    best.map(|(_, i)| i)
}

/// One frame's detections as the diagnoser sees them: the non-NaN ones (`kept`), split by the
/// class thresholds into `above` and `below` (indices into `kept`).
struct FrameView<'a> {
    criterion: &'a MatchCriterion,
    kept: &'a [Detection],
    above: &'a [usize],
    below: &'a [usize],
}

impl FrameView<'_> {
    /// The detections above the threshold of `gt`'s class.
    fn same_class<'b>(&'b self, gt: &'b GroundTruth) -> impl Iterator<Item = &'b usize> + 'b {
        self.above
            .iter()
            .filter(move |&&i| self.kept[i].class == gt.class)
    }

    /// Whether detection `i` matches `gt` under the criterion.
    fn fits(&self, i: usize, gt: &GroundTruth) -> bool {
        self.criterion.quality(&self.kept[i], gt).is_some()
    }

    /// Whether `det` is `gt` but for its class: it overlaps in 2D, or would match with `gt`'s
    /// class.
    fn right_but_class(&self, det: &Detection, gt: &GroundTruth) -> bool {
        let relabelled = Detection {
            class: gt.class,
            ..*det
        };
        det.box2.iou(&gt.box2) >= FOUND_IOU || self.criterion.quality(&relabelled, gt).is_some()
    }

    /// Why the unmatched `gt` was missed; `found` is the depth and lateral error of its best
    /// same-class detection in 2D, if any.
    fn miss_cause(&self, gt: &GroundTruth, found: Option<(f64, f64)>) -> MissCause {
        let kept = self.kept;
        if self.same_class(gt).any(|&i| self.fits(i, gt)) {
            MissCause::Taken
        } else if let Some((depth, lateral)) = found {
            if depth.abs() >= lateral.abs() {
                MissCause::Depth
            } else {
                MissCause::Lateral
            }
        } else if self
            .above
            .iter()
            .filter(|&&i| kept[i].class != gt.class)
            .any(|&i| self.right_but_class(&kept[i], gt))
        {
            MissCause::Class
        } else if self
            .below
            .iter()
            .filter(|&&i| kept[i].class == gt.class)
            .any(|&i| self.fits(i, gt))
        {
            MissCause::Score
        } else if best_iou(kept, self.same_class(gt), gt, OVERLAP_IOU).is_some() {
            MissCause::Box2d
        } else {
            MissCause::Nothing
        }
    }

    /// Why detection `i`, a false positive, is one; `gt_match` is the frame's matching.
    fn fp_cause(
        &self,
        i: usize,
        ground_truth: &[GroundTruth],
        gt_match: &[Option<usize>],
    ) -> FpCause {
        let det = &self.kept[i];
        let same_class = |gt: &&GroundTruth| gt.class == det.class;
        if ground_truth
            .iter()
            .enumerate()
            .any(|(j, gt)| gt.class == det.class && gt_match[j].is_some() && self.fits(i, gt))
        {
            FpCause::Duplicate
        } else if let Some(gt) = ground_truth
            .iter()
            .filter(same_class)
            .filter(|gt| det.box2.iou(&gt.box2) >= FOUND_IOU)
            .max_by(|a, b| det.box2.iou(&a.box2).total_cmp(&det.box2.iou(&b.box2)))
        {
            let (depth, lateral) = depth_lateral_error(det, gt);
            if depth.abs() >= lateral.abs() {
                FpCause::Depth
            } else {
                FpCause::Lateral
            }
        } else if ground_truth
            .iter()
            .filter(|gt| gt.class != det.class)
            .any(|gt| self.right_but_class(det, gt))
        {
            FpCause::Class
        } else if ground_truth
            .iter()
            .filter(same_class)
            .any(|gt| det.box2.iou(&gt.box2) >= OVERLAP_IOU)
        {
            FpCause::Box2d
        } else {
            FpCause::Background
        }
    }
}

impl Diagnoser {
    /// An empty diagnoser at one threshold per class index ([`Class::ALL`] order). The
    /// criterion is assumed valid (as [`crate::Evaluator::new`] checks).
    pub fn new(criterion: MatchCriterion, score_thresholds: [f32; 3]) -> Self {
        Self {
            criterion,
            score_thresholds,
            frames: 0,
            classes: Default::default(),
        }
    }

    /// Matches one frame at the threshold and files its misses and false positives.
    pub fn add_frame(&mut self, detections: &[Detection], ground_truth: &[GroundTruth]) {
        self.frames += 1;
        let kept: Vec<Detection> = detections
            .iter()
            .filter(|d| !d.score.is_nan())
            .copied()
            .collect();
        let above: Vec<usize> = (0..kept.len())
            .filter(|&i| kept[i].score >= self.score_thresholds[kept[i].class.index()])
            .collect();
        let below: Vec<usize> = (0..kept.len())
            .filter(|&i| kept[i].score < self.score_thresholds[kept[i].class.index()])
            .collect();
        // Thresholding is a prefix of the matching order, so matching the kept detections
        // above the threshold gives the evaluator's outcomes.
        let high: Vec<Detection> = above.iter().map(|&i| kept[i]).collect();
        let m = match_frame(&self.criterion, &high, ground_truth);
        let view = FrameView {
            criterion: &self.criterion,
            kept: &kept,
            above: &above,
            below: &below,
        };

        for (j, gt) in ground_truth.iter().enumerate() {
            if gt.ignore {
                continue;
            }
            let acc = &mut self.classes[gt.class.index()];
            acc.n_gt += 1;
            let bucket = range_bucket(range_m(gt));
            acc.range_gt[bucket] += 1;
            let matched = m.gt_match[j].is_some();
            if matched {
                acc.tp += 1;
                acc.range_tp[bucket] += 1;
            }
            let found = best_iou(&kept, view.same_class(gt), gt, FOUND_IOU)
                .map(|i| (i, depth_lateral_error(&kept[i], gt)));
            if let Some((i, (depth, lateral))) = found {
                acc.found_2d += 1;
                acc.found_2d_and_3d += usize::from(view.fits(i, gt));
                acc.depth.push(depth.abs());
                acc.depth_rel.push(depth.abs() / range_m(gt).max(1e-9));
                acc.lateral.push(lateral.abs());
                acc.depth_signed += depth;
            }
            if !matched {
                acc.misses[view.miss_cause(gt, found.map(|(_, e)| e)) as usize] += 1;
            }
        }

        for (h, &i) in above.iter().enumerate() {
            if m.outcomes[h] == Outcome::FalsePositive {
                let cause = view.fp_cause(i, ground_truth, &m.gt_match);
                self.classes[kept[i].class.index()].fps[cause as usize] += 1;
            }
        }
    }

    /// The decomposition of the frames added so far.
    pub fn finish(&self) -> Diagnosis {
        let classes = Class::ALL
            .into_iter()
            .map(|class| {
                let a = &self.classes[class.index()];
                ClassDiagnosis {
                    class,
                    n_gt: a.n_gt,
                    tp: a.tp,
                    misses: MissCause::ALL
                        .into_iter()
                        .map(|c| (c, a.misses[c as usize]))
                        .collect(),
                    false_positives: FpCause::ALL
                        .into_iter()
                        .map(|c| (c, a.fps[c as usize]))
                        .collect(),
                    found_2d: a.found_2d,
                    found_2d_and_3d: a.found_2d_and_3d,
                    depth_error_m: Spread::of(a.depth.clone()),
                    depth_error_rel: Spread::of(a.depth_rel.clone()),
                    lateral_error_m: Spread::of(a.lateral.clone()),
                    depth_bias_m: if a.found_2d > 0 {
                        a.depth_signed / a.found_2d as f64
                    } else {
                        0.0
                    },
                    by_range: (0..RANGE_BUCKETS)
                        .map(|b| RangeRow {
                            range: range_label(b),
                            n_gt: a.range_gt[b],
                            tp: a.range_tp[b],
                        })
                        .collect(),
                }
            })
            .collect();
        Diagnosis {
            criterion: self.criterion.name(),
            score_thresholds: self.score_thresholds,
            frames: self.frames,
            classes,
        }
    }
}

/// One threshold as itself, several as `Car 0.31, Cyc 0.2, Ped 0.25`.
pub fn thresholds_text(t: &[f32; 3]) -> String {
    if t.iter().all(|&x| x == t[0]) {
        return t[0].to_string();
    }
    Class::ALL
        .iter()
        .map(|c| format!("{} {}", c.name(), t[c.index()]))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The decompositions of several sets as Markdown: misses and false positives per cause, the
/// 3D errors of the detections found in 2D, and recall per range bucket.
pub fn markdown_diagnosis(sets: &[(String, Diagnosis)]) -> String {
    let mut s = String::new();
    for (set, d) in sets {
        s += &format!(
            "### {set}\n\n{} frames, {}, score ≥ {}\n\n",
            d.frames,
            d.criterion,
            thresholds_text(&d.score_thresholds)
        );
        s += "| class | objects | found | missed |";
        for c in MissCause::ALL {
            s += &format!(" {} |", c.name());
        }
        s += " false pos. |";
        for c in FpCause::ALL {
            s += &format!(" {} |", c.name());
        }
        s += "\n|---|---:|---:|---:|";
        s += &"---:|".repeat(MissCause::ALL.len() + 1 + FpCause::ALL.len());
        s += "\n";
        for c in &d.classes {
            let fp: usize = c.false_positives.iter().map(|(_, n)| n).sum();
            s += &format!(
                "| {} | {} | {} | {} |",
                c.class,
                c.n_gt,
                c.tp,
                c.n_gt - c.tp
            );
            for (_, n) in &c.misses {
                s += &format!(" {n} |");
            }
            s += &format!(" {fp} |");
            for (_, n) in &c.false_positives {
                s += &format!(" {n} |");
            }
            s += "\n";
        }
        s += "\nFound in 2D (IoU ≥ 0.5) and the 3D centre error of those detections \
              (median / 90th percentile):\n\n\
              | class | found in 2D | of them found in 3D | depth (m) | depth / range | \
              lateral (m) | depth bias (m) |\n|---|---:|---:|---:|---:|---:|---:|\n";
        for c in &d.classes {
            let share = if c.found_2d > 0 {
                format!(
                    "{} ({:.0} %)",
                    c.found_2d_and_3d,
                    100.0 * c.found_2d_and_3d as f64 / c.found_2d as f64
                )
            } else {
                "0".into()
            };
            s += &format!(
                "| {} | {} | {} | {:.2} / {:.2} | {:.3} / {:.3} | {:.2} / {:.2} | {:+.2} |\n",
                c.class,
                c.found_2d,
                share,
                c.depth_error_m.median,
                c.depth_error_m.p90,
                c.depth_error_rel.median,
                c.depth_error_rel.p90,
                c.lateral_error_m.median,
                c.lateral_error_m.p90,
                c.depth_bias_m
            );
        }
        s += "\nRecall per range (matched / objects):\n\n| class |";
        for b in 0..RANGE_BUCKETS {
            s += &format!(" {} |", range_label(b));
        }
        s += "\n|---|";
        s += &"---:|".repeat(RANGE_BUCKETS);
        s += "\n";
        for c in &d.classes {
            s += &format!("| {} |", c.class);
            for r in &c.by_range {
                s += &format!(" {} / {} |", r.tp, r.n_gt);
            }
            s += "\n";
        }
        s += "\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Evaluator;
    use stalefusion_geom::nalgebra::{Point3, Vector3};
    use stalefusion_geom::{Box2, Box3};

    fn gt(class: Class, x: f64, z: f64, box2: Box2) -> GroundTruth {
        GroundTruth::new(
            class,
            box2,
            Box3::in_camera(
                Point3::new(x, 1.0, z),
                Vector3::new(4.0, 1.8, 1.5),
                0.0,
                Vector3::zeros(),
            ),
        )
    }

    fn det(class: Class, score: f32, x: f64, z: f64, box2: Box2) -> Detection {
        Detection {
            class,
            score,
            box2,
            box3: gt(class, x, z, box2).box3,
        }
    }

    fn b(x: f64) -> Box2 {
        Box2::new(x, 100.0, x + 100.0, 160.0)
    }

    #[test]
    fn depth_and_lateral_are_along_and_across_the_line_of_sight() {
        // Object straight ahead at 20 m: depth is z, lateral is x.
        let g = gt(Class::Car, 0.0, 20.0, b(0.0));
        let (d, l) = depth_lateral_error(&det(Class::Car, 1.0, 1.0, 23.0, b(0.0)), &g);
        assert!(
            (d - 3.0).abs() < 1e-12 && (l.abs() - 1.0).abs() < 1e-12,
            "{d} {l}"
        );
        // Object at 45°: 1 m outwards along the diagonal is pure depth.
        let g = gt(Class::Car, 10.0, 10.0, b(0.0));
        let s = 1.0 / 2f64.sqrt();
        let (d, l) = depth_lateral_error(&det(Class::Car, 1.0, 10.0 + s, 10.0 + s, b(0.0)), &g);
        assert!((d - 1.0).abs() < 1e-12 && l.abs() < 1e-12, "{d} {l}");
    }

    #[test]
    fn each_miss_and_false_positive_gets_its_cause() {
        let c = MatchCriterion::bev_center();
        let mut diag = Diagnoser::new(c, [0.5; 3]);
        let mut eval = Evaluator::new(c).expect("criterion");
        let frames: Vec<(Vec<Detection>, Vec<GroundTruth>)> = vec![
            // Found in 2D, 3 m too far: a depth miss and a depth false positive.
            (
                vec![det(Class::Car, 0.9, 0.0, 23.0, b(0.0))],
                vec![gt(Class::Car, 0.0, 20.0, b(0.0))],
            ),
            // Found in 2D, 3 m to the side: lateral.
            (
                vec![det(Class::Car, 0.9, 3.0, 20.0, b(0.0))],
                vec![gt(Class::Car, 0.0, 20.0, b(0.0))],
            ),
            // Right place, wrong class: a class miss (Ped) and a class false positive (Car).
            (
                vec![det(Class::Car, 0.9, 0.0, 10.0, b(0.0))],
                vec![gt(Class::Ped, 0.0, 10.0, b(0.0))],
            ),
            // Right place, score below the threshold.
            (
                vec![det(Class::Cyc, 0.2, 0.0, 10.0, b(0.0))],
                vec![gt(Class::Cyc, 0.0, 10.0, b(0.0))],
            ),
            // Two detections of one car: a TP and a duplicate; a far car nobody found; a
            // detection on empty road.
            (
                vec![
                    det(Class::Car, 0.9, 0.0, 30.0, b(0.0)),
                    det(Class::Car, 0.8, 0.5, 30.0, b(0.0)),
                    det(Class::Car, 0.7, -20.0, 5.0, b(900.0)),
                ],
                vec![
                    gt(Class::Car, 0.0, 30.0, b(0.0)),
                    gt(Class::Car, 10.0, 50.0, b(500.0)),
                ],
            ),
            // Two cars 1.5 m apart and one detection between them: the second is taken.
            (
                vec![det(Class::Car, 0.9, 0.75, 25.0, b(10.0))],
                vec![
                    gt(Class::Car, 0.0, 25.0, b(0.0)),
                    gt(Class::Car, 1.5, 25.0, b(20.0)),
                ],
            ),
            // A loose 2D overlap only (IoU 1/3), 10 m off.
            (
                vec![det(Class::Ped, 0.9, 0.0, 20.0, b(50.0))],
                vec![gt(Class::Ped, 0.0, 30.0, b(0.0))],
            ),
        ];
        for (d, g) in &frames {
            diag.add_frame(d, g);
            eval.add_frame(d, g);
        }
        let d = diag.finish();
        let car = d.class(Class::Car);
        let (ped, cyc) = (d.class(Class::Ped), d.class(Class::Cyc));
        assert_eq!(car.misses_of(MissCause::Depth), 1);
        assert_eq!(car.misses_of(MissCause::Lateral), 1);
        assert_eq!(car.misses_of(MissCause::Nothing), 1);
        assert_eq!(car.misses_of(MissCause::Taken), 1);
        assert_eq!(ped.misses_of(MissCause::Class), 1);
        assert_eq!(ped.misses_of(MissCause::Box2d), 1);
        assert_eq!(cyc.misses_of(MissCause::Score), 1);
        assert_eq!(car.false_positives_of(FpCause::Depth), 1);
        assert_eq!(car.false_positives_of(FpCause::Lateral), 1);
        assert_eq!(car.false_positives_of(FpCause::Class), 1);
        assert_eq!(car.false_positives_of(FpCause::Duplicate), 1);
        assert_eq!(car.false_positives_of(FpCause::Background), 1);
        assert_eq!(ped.false_positives_of(FpCause::Box2d), 1);
        // Car: found in 2D at 20 m (twice, 3 m off in depth and laterally), at 30 m, and both
        // cars at 25 m (by the one detection, 0.75 m from each).
        assert_eq!((car.found_2d, car.found_2d_and_3d), (5, 3));
        let bias = (3.0 - 0.75 * 1.5 / 1.5f64.hypot(25.0)) / 5.0;
        assert!(
            (car.depth_bias_m - bias).abs() < 1e-9,
            "{}",
            car.depth_bias_m
        );
        assert_eq!(car.depth_error_m.median, 0.0);
        assert_eq!(car.depth_error_m.p90, 3.0);
        // The causes add up to the evaluator's misses and false positives.
        let result = eval.finish(0.5);
        for c in &d.classes {
            let m = result.class(c.class);
            let misses: usize = c.misses.iter().map(|(_, n)| n).sum();
            let fps: usize = c.false_positives.iter().map(|(_, n)| n).sum();
            assert_eq!((c.n_gt, c.tp, misses, fps), (m.n_gt, m.tp, m.r#fn, m.fp));
        }
        // Range buckets: cars at 20, 20, 30, 25, 25 m and 51 m (10, 50).
        let rows: Vec<(usize, usize)> = car.by_range.iter().map(|r| (r.n_gt, r.tp)).collect();
        assert_eq!(rows, vec![(0, 0), (5, 2), (1, 0)]);
        let md = markdown_diagnosis(&[("synchronized".into(), d.clone())]);
        assert!(md.contains("| Car | 6 | 2 | 4 |"), "{md}");
    }
}
