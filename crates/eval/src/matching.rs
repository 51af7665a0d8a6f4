//! Greedy one-to-one matching of one frame's detections to its ground truth.
//!
//! Detections are visited by descending score (ties by input index); each takes the best
//! still-unmatched ground-truth box of its class that satisfies the criterion, preferring a
//! non-ignored box over an ignored one. Because a detection's match depends only on the
//! detections before it, the matches of the detections above any score threshold are exactly
//! what re-matching only those detections would give: thresholding is a prefix of the order.

use serde::{Deserialize, Serialize};
use stalefusion_geom::{Box2, Box3, Class, Detection};

use crate::criterion::MatchCriterion;

/// One ground-truth object of one frame, as the evaluator sees it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// The object's class.
    pub class: Class,
    /// The 2D box in pixels (projected 3D box, clipped to the image).
    pub box2: Box2,
    /// The 3D box in the camera frame at `T_C` (OpenCV axes).
    pub box3: Box3,
    /// Neither a miss when not found nor a false positive when found (too small, too few
    /// points, mostly outside the image; see `docs/data.md`).
    pub ignore: bool,
}

impl GroundTruth {
    /// A ground-truth object that counts (not ignored).
    pub fn new(class: Class, box2: Box2, box3: Box3) -> Self {
        Self {
            class,
            box2,
            box3,
            ignore: false,
        }
    }

    /// The same object marked ignore.
    pub fn ignored(self) -> Self {
        Self {
            ignore: true,
            ..self
        }
    }
}

/// What became of one detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Matched the non-ignored ground-truth box with this index: a true positive.
    TruePositive {
        /// Index into the frame's ground truth.
        gt: usize,
    },
    /// Matched no ground-truth box: a false positive.
    FalsePositive,
    /// Matched the ignored ground-truth box with this index: neither TP nor FP.
    Ignored {
        /// Index into the frame's ground truth.
        gt: usize,
    },
}

/// The matching of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMatch {
    /// Detection indices by descending score, ties by index (the matching order).
    pub order: Vec<usize>,
    /// The outcome of each detection, indexed like the input detections.
    pub outcomes: Vec<Outcome>,
    /// For each ground-truth box, the index of the detection matched to it, if any.
    pub gt_match: Vec<Option<usize>>,
}

impl FrameMatch {
    /// Number of true positives.
    pub fn tp(&self) -> usize {
        self.count(|o| matches!(o, Outcome::TruePositive { .. }))
    }

    /// Number of false positives.
    pub fn fp(&self) -> usize {
        self.count(|o| matches!(o, Outcome::FalsePositive))
    }

    /// Indices of the non-ignored ground-truth boxes no detection matched (the misses).
    pub fn missed(&self, ground_truth: &[GroundTruth]) -> Vec<usize> {
        (0..ground_truth.len())
            .filter(|&j| !ground_truth[j].ignore && self.gt_match[j].is_none())
            .collect()
    }

    fn count(&self, f: impl Fn(&Outcome) -> bool) -> usize {
        self.outcomes.iter().filter(|o| f(o)).count()
    }
}

/// Detection indices by descending score, ties by ascending index. A NaN score sorts last.
pub fn score_order(detections: &[Detection]) -> Vec<usize> {
    let key = |s: f32| if s.is_nan() { f32::NEG_INFINITY } else { s };
    let mut order: Vec<usize> = (0..detections.len()).collect();
    // `sort_by` is stable, so equal scores keep ascending index order.
    order.sort_by(|&a, &b| key(detections[b].score).total_cmp(&key(detections[a].score)));
    order
}

/// Matches one frame's detections to its ground truth (all classes; a detection only ever
/// matches a box of its own class). See the module docs for the rule.
pub fn match_frame(
    criterion: &MatchCriterion,
    detections: &[Detection],
    ground_truth: &[GroundTruth],
) -> FrameMatch {
    let order = score_order(detections);
    let mut outcomes = vec![Outcome::FalsePositive; detections.len()];
    let mut gt_match: Vec<Option<usize>> = vec![None; ground_truth.len()];
    for &i in &order {
        let det = &detections[i];
        // Best candidate among non-ignored boxes, and among ignored ones: (quality, index).
        let mut best: [Option<(f64, usize)>; 2] = [None, None];
        for (j, gt) in ground_truth.iter().enumerate() {
            if gt.class != det.class || gt_match[j].is_some() {
                continue;
            }
            let Some(q) = criterion.quality(det, gt) else {
                continue;
            };
            let slot = &mut best[usize::from(gt.ignore)];
            // Strictly better only, so among equals the lowest index wins.
            if slot.is_none_or(|(bq, _)| q > bq) {
                *slot = Some((q, j));
            }
        }
        if let Some((_, j)) = best[0] {
            gt_match[j] = Some(i);
            outcomes[i] = Outcome::TruePositive { gt: j };
        } else if let Some((_, j)) = best[1] {
            gt_match[j] = Some(i);
            outcomes[i] = Outcome::Ignored { gt: j };
        }
    }
    FrameMatch {
        order,
        outcomes,
        gt_match,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use stalefusion_geom::nalgebra::{Point3, Vector3};

    /// A box at `(x, z)` on the camera ground plane (y = 1 m below the camera).
    pub(crate) fn box3_at(x: f64, z: f64) -> Box3 {
        Box3::in_camera(
            Point3::new(x, 1.0, z),
            Vector3::new(4.0, 1.8, 1.5),
            0.0,
            Vector3::zeros(),
        )
    }

    /// A 2D box derived from the ground position so distinct positions do not overlap.
    pub(crate) fn box2_at(x: f64, z: f64) -> Box2 {
        let u = 100.0 * x + 10.0 * z;
        Box2::new(u, 100.0, u + 50.0, 150.0)
    }

    pub(crate) fn det(class: Class, score: f32, x: f64, z: f64) -> Detection {
        Detection {
            class,
            score,
            box2: box2_at(x, z),
            box3: box3_at(x, z),
        }
    }

    pub(crate) fn gt(class: Class, x: f64, z: f64) -> GroundTruth {
        GroundTruth::new(class, box2_at(x, z), box3_at(x, z))
    }

    fn bev() -> MatchCriterion {
        MatchCriterion::bev_center()
    }

    #[test]
    fn perfect_detections_all_match() {
        let gts = [gt(Class::Car, 0.0, 10.0), gt(Class::Ped, 3.0, 8.0)];
        let dets = [
            det(Class::Ped, 0.7, 3.0, 8.0),
            det(Class::Car, 0.9, 0.0, 10.0),
        ];
        let m = match_frame(&bev(), &dets, &gts);
        assert_eq!(m.order, vec![1, 0]);
        assert_eq!(m.outcomes[0], Outcome::TruePositive { gt: 1 });
        assert_eq!(m.outcomes[1], Outcome::TruePositive { gt: 0 });
        assert_eq!((m.tp(), m.fp()), (2, 0));
        assert!(m.missed(&gts).is_empty());
    }

    #[test]
    fn wrong_class_is_fp_and_its_gt_is_missed() {
        let gts = [gt(Class::Car, 0.0, 10.0)];
        let dets = [det(Class::Cyc, 0.9, 0.0, 10.0)];
        let m = match_frame(&bev(), &dets, &gts);
        assert_eq!(m.outcomes, vec![Outcome::FalsePositive]);
        assert_eq!(m.missed(&gts), vec![0]);
    }

    #[test]
    fn car_radius_two_metres_inclusive() {
        let gts = [gt(Class::Car, 0.0, 20.0)];
        // Along z (depth), along x and diagonal: inside, on and outside 2 m.
        for (dx, dz, hit) in [
            (0.0, 1.999, true),
            (0.0, 2.001, false),
            (1.999, 0.0, true),
            (-2.001, 0.0, false),
            (1.4, 1.4, true),    // 1.98 m
            (1.42, 1.42, false), // 2.008 m
            (0.0, -2.0, true),   // exactly on the radius
        ] {
            let d = det(Class::Car, 0.5, dx, 20.0 + dz);
            let m = match_frame(&bev(), &[d], &gts);
            assert_eq!(m.tp() == 1, hit, "offset ({dx}, {dz})");
        }
    }

    #[test]
    fn height_difference_is_not_part_of_the_distance() {
        let gts = [gt(Class::Ped, 0.0, 20.0)];
        let mut d = det(Class::Ped, 0.5, 0.0, 20.0);
        d.box3.center.y += 5.0;
        assert_eq!(match_frame(&bev(), &[d], &gts).tp(), 1);
    }

    #[test]
    fn ped_radius_one_metre() {
        let gts = [gt(Class::Ped, 5.0, 15.0)];
        for (dx, hit) in [
            (0.999, true),
            (1.001, false),
            (-0.999, true),
            (-1.001, false),
        ] {
            let d = det(Class::Ped, 0.5, 5.0 + dx, 15.0);
            assert_eq!(match_frame(&bev(), &[d], &gts).tp() == 1, hit, "dx {dx}");
        }
        // A Car at 1.5 m from a Car GT matches (2 m radius); a Ped at 1.5 m does not.
        let car = [gt(Class::Car, 5.0, 15.0)];
        assert_eq!(
            match_frame(&bev(), &[det(Class::Car, 0.5, 6.5, 15.0)], &car).tp(),
            1
        );
        assert_eq!(
            match_frame(&bev(), &[det(Class::Ped, 0.5, 6.5, 15.0)], &gts).tp(),
            0
        );
    }

    #[test]
    fn two_detections_on_one_gt_higher_score_wins() {
        let gts = [gt(Class::Car, 0.0, 10.0)];
        // The lower-scored detection is closer and listed first; the higher score still wins.
        let dets = [
            det(Class::Car, 0.6, 0.0, 10.0),
            det(Class::Car, 0.8, 0.5, 10.0),
        ];
        let m = match_frame(&bev(), &dets, &gts);
        assert_eq!(m.outcomes[1], Outcome::TruePositive { gt: 0 });
        assert_eq!(m.outcomes[0], Outcome::FalsePositive);
        assert_eq!((m.tp(), m.fp()), (1, 1));
        // Equal scores: the lower index goes first.
        let dets = [
            det(Class::Car, 0.7, 0.5, 10.0),
            det(Class::Car, 0.7, 0.0, 10.0),
        ];
        let m = match_frame(&bev(), &dets, &gts);
        assert_eq!(m.order, vec![0, 1]);
        assert_eq!(m.outcomes[0], Outcome::TruePositive { gt: 0 });
    }

    #[test]
    fn detection_takes_the_closest_unmatched_gt() {
        let gts = [gt(Class::Car, 0.0, 10.0), gt(Class::Car, 1.0, 10.0)];
        let dets = [
            det(Class::Car, 0.9, 0.9, 10.0),
            det(Class::Car, 0.8, 0.9, 10.0),
        ];
        let m = match_frame(&bev(), &dets, &gts);
        assert_eq!(m.outcomes[0], Outcome::TruePositive { gt: 1 });
        assert_eq!(m.outcomes[1], Outcome::TruePositive { gt: 0 });
    }

    #[test]
    fn ignore_semantics() {
        // A detection on an ignored GT is neither TP nor FP; the ignored GT is no miss.
        let gts = [
            gt(Class::Ped, 0.0, 10.0).ignored(),
            gt(Class::Ped, 5.0, 10.0),
        ];
        let dets = [det(Class::Ped, 0.9, 0.0, 10.0)];
        let m = match_frame(&bev(), &dets, &gts);
        assert_eq!(m.outcomes, vec![Outcome::Ignored { gt: 0 }]);
        assert_eq!((m.tp(), m.fp()), (0, 0));
        assert_eq!(m.missed(&gts), vec![1]);
        // A non-ignored GT is preferred even when an ignored one is closer.
        let gts = [
            gt(Class::Car, 0.0, 10.0).ignored(),
            gt(Class::Car, 1.5, 10.0),
        ];
        let m = match_frame(&bev(), &[det(Class::Car, 0.9, 0.2, 10.0)], &gts);
        assert_eq!(m.outcomes, vec![Outcome::TruePositive { gt: 1 }]);
        assert!(m.missed(&gts).is_empty());
        // An unmatched ignored GT is not a miss.
        let gts = [gt(Class::Car, 0.0, 10.0).ignored()];
        let m = match_frame(&bev(), &[], &gts);
        assert!(m.missed(&gts).is_empty());
    }

    #[test]
    fn iou_criterion() {
        let c = MatchCriterion::iou2d();
        let b = Box2::new(0.0, 0.0, 100.0, 100.0);
        let mk_gt = |b: Box2| GroundTruth::new(Class::Car, b, box3_at(50.0, 50.0));
        let mk_det = |b: Box2, s: f32| Detection {
            class: Class::Car,
            score: s,
            box2: b,
            box3: box3_at(0.0, 0.0),
        };
        // Shifted by 33 px: IoU = 67/133 = 0.504 (match); by 34 px: 66/134 = 0.493 (no match).
        let gts = [mk_gt(b)];
        let m = match_frame(&c, &[mk_det(Box2::new(33.0, 0.0, 133.0, 100.0), 0.9)], &gts);
        assert_eq!(m.tp(), 1);
        let m = match_frame(&c, &[mk_det(Box2::new(34.0, 0.0, 134.0, 100.0), 0.9)], &gts);
        assert_eq!(m.tp(), 0);
        // The 3D centres are 70 m apart: the BEV criterion would not match.
        assert_eq!(
            match_frame(
                &bev(),
                &[mk_det(Box2::new(33.0, 0.0, 133.0, 100.0), 0.9)],
                &gts
            )
            .tp(),
            0
        );
        // The highest-IoU GT is taken.
        let gts = [mk_gt(Box2::new(20.0, 0.0, 120.0, 100.0)), mk_gt(b)];
        let m = match_frame(&c, &[mk_det(Box2::new(5.0, 0.0, 105.0, 100.0), 0.9)], &gts);
        assert_eq!(m.outcomes, vec![Outcome::TruePositive { gt: 1 }]);
    }

    #[test]
    fn nan_scores_sort_last() {
        let dets = [
            det(Class::Car, f32::NAN, 0.0, 10.0),
            det(Class::Car, 0.1, 0.0, 10.0),
        ];
        assert_eq!(score_order(&dets), vec![1, 0]);
    }
}
