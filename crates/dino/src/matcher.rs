//! The Hungarian matcher of DETR/DINO: per image, the one-to-one assignment of queries to
//! ground-truth objects that minimizes
//!
//! `C = w_class·C_class + w_l1·‖b − b̂‖₁ − w_giou·GIoU(b, b̂) + w_3d·‖t − t̂‖₁`
//!
//! with DINO's focal class cost at the target class `k`:
//! `C_class = α (1 − p_k)^γ (−log p_k) − (1 − α) p_k^γ (−log(1 − p_k))`, `p = σ(logit)`.
//! The 2D and 3D heads share the queries, so one assignment serves both. The rectangular
//! assignment (more queries than targets) is solved by `lsap`, the port of SciPy's
//! `linear_sum_assignment`.

use burn::config::Config;

use crate::boxes::{cxcywh_to_xyxy, giou};

/// The matcher's cost weights (DINO defaults: class 2, L1 5, GIoU 2) and focal parameters.
#[derive(Config, Debug, PartialEq)]
pub struct MatcherConfig {
    /// Weight of the focal class cost.
    #[config(default = 2.0)]
    pub cost_class: f32,
    /// Weight of the L1 distance of the normalized `(cx, cy, w, h)` boxes.
    #[config(default = 5.0)]
    pub cost_bbox: f32,
    /// Weight of the negative generalized IoU of the boxes.
    #[config(default = 2.0)]
    pub cost_giou: f32,
    /// Weight of the L1 distance of the 3D targets; `0` leaves them out.
    #[config(default = 0.0)]
    pub cost_3d: f32,
    /// Focal α of the class cost.
    #[config(default = 0.25)]
    pub focal_alpha: f32,
    /// Focal γ of the class cost.
    #[config(default = 2.0)]
    pub focal_gamma: f32,
}

/// Why an assignment could not be solved.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AssignmentError {
    /// The cost matrix has NaN or infinite entries, or its size does not match.
    #[error("the cost matrix is malformed (wrong size, NaN or infinite entries)")]
    Invalid,
    /// No complete assignment exists.
    #[error("the assignment is infeasible")]
    Infeasible,
}

/// An optimal assignment: `rows[i]` is matched to `cols[i]`; `rows` is increasing and has
/// `min(n_rows, n_cols)` entries (SciPy's `linear_sum_assignment` convention).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Assignment {
    /// Matched row indices, increasing.
    pub rows: Vec<usize>,
    /// The column matched to each row.
    pub cols: Vec<usize>,
}

impl Assignment {
    /// The total cost of the assignment in a row-major `n_rows × n_cols` matrix.
    pub fn total_cost(&self, cost: &[f64], n_cols: usize) -> f64 {
        self.rows
            .iter()
            .zip(&self.cols)
            .map(|(&r, &c)| cost[r * n_cols + c])
            .sum()
    }
}

/// The minimum-cost assignment of a row-major `n_rows × n_cols` cost matrix (rectangular
/// allowed): SciPy's `linear_sum_assignment(cost)`.
pub fn linear_sum_assignment(
    cost: &[f64],
    n_rows: usize,
    n_cols: usize,
) -> Result<Assignment, AssignmentError> {
    if cost.len() != n_rows * n_cols {
        return Err(AssignmentError::Invalid);
    }
    let cost = cost.to_vec();
    let (rows, cols) = lsap::solve(n_rows, n_cols, &cost, false).map_err(|e| match e {
        lsap::LSAPError::Invalid => AssignmentError::Invalid,
        lsap::LSAPError::Infeasible => AssignmentError::Infeasible,
    })?;
    Ok(Assignment { rows, cols })
}

/// One image's predictions, on the host.
#[derive(Debug, Clone, Copy)]
pub struct Predictions<'a> {
    /// Class logits, row-major `[Q, K]`.
    pub logits: &'a [f32],
    /// The number of classes `K`.
    pub num_classes: usize,
    /// Boxes `(cx, cy, w, h)` normalized to the image, `[Q]`.
    pub boxes: &'a [[f32; 4]],
    /// 3D targets, row-major `[Q, D]` (used when `cost_3d > 0`).
    pub targets_3d: Option<&'a [f32]>,
}

/// One image's ground truth.
#[derive(Debug, Clone, Copy)]
pub struct Targets<'a> {
    /// Class index of each object, `[T]`.
    pub labels: &'a [usize],
    /// Boxes `(cx, cy, w, h)` normalized to the image, `[T]`.
    pub boxes: &'a [[f32; 4]],
    /// 3D targets, row-major `[T, D]` (used when `cost_3d > 0`).
    pub targets_3d: Option<&'a [f32]>,
}

/// A query ↔ object matching of one image: `queries[i]` predicts `objects[i]`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Matching {
    /// Matched query indices, increasing.
    pub queries: Vec<usize>,
    /// The object matched to each query.
    pub objects: Vec<usize>,
}

/// The Hungarian matcher.
#[derive(Debug, Clone)]
pub struct HungarianMatcher {
    config: MatcherConfig,
}

impl MatcherConfig {
    /// The matcher with these weights.
    pub fn init(&self) -> HungarianMatcher {
        HungarianMatcher {
            config: self.clone(),
        }
    }
}

impl HungarianMatcher {
    /// The weights and focal parameters.
    pub fn config(&self) -> &MatcherConfig {
        &self.config
    }

    /// The cost matrix, row-major `[Q, T]`.
    ///
    /// # Panics
    /// If the slices' sizes disagree, or `cost_3d > 0` and a side lacks 3D targets.
    pub fn cost_matrix(&self, pred: &Predictions, targets: &Targets) -> Vec<f64> {
        let c = &self.config;
        let (q, t, k) = (pred.boxes.len(), targets.boxes.len(), pred.num_classes);
        assert_eq!(pred.logits.len(), q * k, "matcher: logits are not [Q, K]");
        assert_eq!(targets.labels.len(), t, "matcher: one label per target box");
        let use_3d = c.cost_3d != 0.0;
        let (p3, t3, d3) = if use_3d {
            let p3 = pred
                .targets_3d
                .expect("matcher: cost_3d > 0 needs predicted 3D targets");
            let t3 = targets
                .targets_3d
                .expect("matcher: cost_3d > 0 needs ground-truth 3D targets");
            let d3 = p3
                .len()
                .checked_div(q)
                .or(t3.len().checked_div(t))
                .unwrap_or(0);
            assert_eq!(
                p3.len(),
                q * d3,
                "matcher: predicted 3D targets are not [Q, D]"
            );
            assert_eq!(
                t3.len(),
                t * d3,
                "matcher: ground-truth 3D targets are not [T, D]"
            );
            (p3, t3, d3)
        } else {
            (&[][..], &[][..], 0)
        };
        let (alpha, gamma) = (c.focal_alpha, c.focal_gamma);
        let mut cost = vec![0.0f64; q * t];
        for i in 0..q {
            let pred_xyxy = cxcywh_to_xyxy(pred.boxes[i]);
            for j in 0..t {
                let label = targets.labels[j];
                assert!(label < k, "matcher: label {label} is not below {k} classes");
                let prob = sigmoid(pred.logits[i * k + label]);
                let neg = (1.0 - alpha) * prob.powf(gamma) * -(1.0 - prob + 1e-8).ln();
                let pos = alpha * (1.0 - prob).powf(gamma) * -(prob + 1e-8).ln();
                let l1: f32 = pred.boxes[i]
                    .iter()
                    .zip(&targets.boxes[j])
                    .map(|(a, b)| (a - b).abs())
                    .sum();
                let g = giou(pred_xyxy, cxcywh_to_xyxy(targets.boxes[j]));
                let mut total = c.cost_class * (pos - neg) + c.cost_bbox * l1 - c.cost_giou * g;
                if use_3d {
                    let l1_3d: f32 = p3[i * d3..(i + 1) * d3]
                        .iter()
                        .zip(&t3[j * d3..(j + 1) * d3])
                        .map(|(a, b)| (a - b).abs())
                        .sum();
                    total += c.cost_3d * l1_3d;
                }
                cost[i * t + j] = f64::from(total);
            }
        }
        cost
    }

    /// The optimal matching of one image's queries to its objects.
    pub fn match_image(
        &self,
        pred: &Predictions,
        targets: &Targets,
    ) -> Result<Matching, AssignmentError> {
        let (q, t) = (pred.boxes.len(), targets.boxes.len());
        let cost = self.cost_matrix(pred, targets);
        let a = linear_sum_assignment(&cost, q, t)?;
        Ok(Matching {
            queries: a.rows,
            objects: a.cols,
        })
    }
}

/// The logistic function of one logit (host side).
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two queries, two objects: each query sits on one object with its class confident.
    #[test]
    fn matches_the_obvious_pairs() {
        let matcher = MatcherConfig::new().init();
        let logits = [-4.0, 4.0, 4.0, -4.0];
        let boxes = [[0.7, 0.7, 0.2, 0.2], [0.2, 0.3, 0.1, 0.2]];
        let pred = Predictions {
            logits: &logits,
            num_classes: 2,
            boxes: &boxes,
            targets_3d: None,
        };
        let gt_boxes = [[0.21, 0.3, 0.1, 0.2], [0.7, 0.69, 0.2, 0.2]];
        let targets = Targets {
            labels: &[0, 1],
            boxes: &gt_boxes,
            targets_3d: None,
        };
        let m = matcher.match_image(&pred, &targets).unwrap();
        assert_eq!(m.queries, vec![0, 1]);
        assert_eq!(m.objects, vec![1, 0]);
    }

    /// The class cost at p = σ(0) = 1/2, γ = 2: α/4·ln 2 − (1 − α)/4·ln 2 = −ln 2 / 8 for α = 1/4.
    #[test]
    fn class_cost_hand_derived() {
        let matcher = MatcherConfig::new()
            .with_cost_bbox(0.0)
            .with_cost_giou(0.0)
            .with_cost_class(1.0)
            .init();
        let pred = Predictions {
            logits: &[0.0],
            num_classes: 1,
            boxes: &[[0.5, 0.5, 0.1, 0.1]],
            targets_3d: None,
        };
        let targets = Targets {
            labels: &[0],
            boxes: &[[0.5, 0.5, 0.1, 0.1]],
            targets_3d: None,
        };
        let cost = matcher.cost_matrix(&pred, &targets);
        assert!(
            (cost[0] + std::f64::consts::LN_2 / 8.0).abs() < 1e-6,
            "{}",
            cost[0]
        );
    }

    #[test]
    fn empty_targets_match_nothing() {
        let matcher = MatcherConfig::new().init();
        let pred = Predictions {
            logits: &[0.0, 1.0],
            num_classes: 1,
            boxes: &[[0.5; 4], [0.2; 4]],
            targets_3d: None,
        };
        let targets = Targets {
            labels: &[],
            boxes: &[],
            targets_3d: None,
        };
        assert_eq!(
            matcher.match_image(&pred, &targets).unwrap(),
            Matching::default()
        );
    }

    #[test]
    fn malformed_costs_are_errors() {
        assert_eq!(
            linear_sum_assignment(&[1.0, f64::NAN], 1, 2),
            Err(AssignmentError::Invalid)
        );
        assert_eq!(
            linear_sum_assignment(&[1.0], 1, 2),
            Err(AssignmentError::Invalid)
        );
    }
}
