//! Detection losses of DETR/DINO: sigmoid focal loss for classes, L1 and GIoU for 2D boxes,
//! L1 for 3D targets. Each is a sum normalized by the number of ground-truth boxes, as DETR
//! normalizes (`num_boxes`, at least 1).

use burn::tensor::Tensor;
use burn::tensor::activation::{sigmoid, softplus};

use crate::boxes::{box_cxcywh_to_xyxy, generalized_box_iou_aligned};

/// The focal loss of Lin et al. (2017) on sigmoid logits.
///
/// `FL = −α_t (1 − p_t)^γ log p_t`, with `p = σ(x)`, `p_t = p·t + (1 − p)(1 − t)`,
/// `α_t = α·t + (1 − α)(1 − t)`; `log p_t` is taken as minus the binary cross entropy with
/// logits (numerically stable). `logits` and `targets` (one-hot, `0`/`1`, or soft) are `[N, K]`.
///
/// Returns `Σ FL / num_boxes`. With `N = B·Q` this equals DINO's
/// `sigmoid_focal_loss(...) * Q` (`loss.mean(1).sum() / num_boxes` times the query count).
pub fn sigmoid_focal_loss(
    logits: Tensor<2>,
    targets: Tensor<2>,
    num_boxes: f32,
    alpha: f32,
    gamma: f32,
) -> Tensor<1> {
    let p = sigmoid(logits.clone());
    // BCE with logits: softplus(x) − x·t. (The common `max(x, 0) − x·t + log(1 + exp(−|x|))`
    // has kinks at 0 that autodiff resolves to a wrong subgradient there.)
    let ce = softplus(logits.clone(), 1.0) - logits * targets.clone();
    let p_t = p.clone() * targets.clone() + (p.neg() + 1.0) * (targets.clone().neg() + 1.0);
    let modulating = (p_t.neg() + 1.0).powf_scalar(gamma);
    let alpha_t = targets.clone().mul_scalar(alpha) + (targets.neg() + 1.0).mul_scalar(1.0 - alpha);
    (alpha_t * modulating * ce)
        .sum()
        .div_scalar(num_boxes.max(1.0))
}

/// L1 loss `Σ |pred − target| / num_boxes` over matched pairs `[N, D]` (2D boxes or 3D
/// targets).
pub fn l1_loss(pred: Tensor<2>, target: Tensor<2>, num_boxes: f32) -> Tensor<1> {
    (pred - target).abs().sum().div_scalar(num_boxes.max(1.0))
}

/// GIoU loss `Σ (1 − GIoU) / num_boxes` over matched `(cx, cy, w, h)` boxes `[N, 4]`.
pub fn giou_loss(pred_cxcywh: Tensor<2>, target_cxcywh: Tensor<2>, num_boxes: f32) -> Tensor<1> {
    let g = generalized_box_iou_aligned(
        box_cxcywh_to_xyxy(pred_cxcywh),
        box_cxcywh_to_xyxy(target_cxcywh),
    );
    (g.neg() + 1.0).sum().div_scalar(num_boxes.max(1.0))
}

/// The focal loss of one sigmoid probability `p` against a binary target `t`, on host floats
/// (the elementwise formula, used by tests and as documentation of the tensor version).
pub fn focal_term(logit: f32, target: f32, alpha: f32, gamma: f32) -> f32 {
    let p = 1.0 / (1.0 + (-logit).exp());
    let ce = logit.max(0.0) - logit * target + (-logit.abs()).exp().ln_1p();
    let p_t = p * target + (1.0 - p) * (1.0 - target);
    let alpha_t = alpha * target + (1.0 - alpha) * (1.0 - target);
    alpha_t * (1.0 - p_t).powf(gamma) * ce
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    /// The gradient of the focal loss against central differences of [`focal_term`], at
    /// logits including 0 (where the stable BCE formulas have a kink) and large magnitudes.
    #[test]
    fn focal_gradient_matches_finite_differences() {
        let device = Device::flex().autodiff();
        let xs = [0.0f32, -0.7, 1.3, -12.0, 25.0, 0.0];
        let ts = [1.0f32, 0.0, 1.0, 1.0, 0.0, 0.0];
        let leaf =
            Tensor::<2>::from_data(TensorData::new(xs.to_vec(), [3, 2]), &device).require_grad();
        let targets = Tensor::<2>::from_data(TensorData::new(ts.to_vec(), [3, 2]), &device);
        let loss = sigmoid_focal_loss(leaf.clone(), targets, 2.0, 0.25, 2.0);
        let grads = loss.backward();
        let g = leaf
            .grad(&grads)
            .expect("logit gradient")
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        for ((x, t), g) in xs.iter().zip(&ts).zip(&g) {
            let (x, h) = (f64::from(*x), 1e-2);
            let f = |x: f64| f64::from(focal_term(x as f32, *t, 0.25, 2.0));
            let fd = (f(x + h) - f(x - h)) / (2.0 * h) / 2.0;
            assert!(
                (f64::from(*g) - fd).abs() < 1e-4,
                "x {x}, t {t}: {g} vs {fd}"
            );
        }
    }
}
