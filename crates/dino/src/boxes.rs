//! 2D box utilities: `(cx, cy, w, h)` ↔ `(x1, y1, x2, y2)`, IoU and generalized IoU
//! (Rezatofighi et al. 2019: `GIoU = IoU − (C − U) / C`, with `C` the area of the smallest
//! enclosing box and `U` the union area).
//!
//! Each function comes twice: on plain `[f32; 4]` boxes (the matcher, host code) and on Burn
//! tensors of boxes `[N, 4]` (the losses, differentiable). Degenerate boxes (zero area) are the
//! caller's business, as in torchvision: their IoU divides by zero.

use burn::tensor::Tensor;

/// `(cx, cy, w, h)` → `(x1, y1, x2, y2)`.
pub fn cxcywh_to_xyxy([cx, cy, w, h]: [f32; 4]) -> [f32; 4] {
    [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
}

/// `(x1, y1, x2, y2)` → `(cx, cy, w, h)`.
pub fn xyxy_to_cxcywh([x1, y1, x2, y2]: [f32; 4]) -> [f32; 4] {
    [(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1]
}

/// The area of an `(x1, y1, x2, y2)` box.
pub fn area([x1, y1, x2, y2]: [f32; 4]) -> f32 {
    (x2 - x1) * (y2 - y1)
}

/// IoU and union area of two `(x1, y1, x2, y2)` boxes (the host IoU of whole boxes is
/// `stalefusion_geom::Box2::iou`; this one serves [`giou`] in the matcher's `f32` costs).
fn iou_union(a: [f32; 4], b: [f32; 4]) -> (f32, f32) {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    let union = area(a) + area(b) - inter;
    (inter / union, union)
}

/// Generalized IoU of two `(x1, y1, x2, y2)` boxes, in `-1..=1`.
pub fn giou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let (iou, union) = iou_union(a, b);
    let w = (a[2].max(b[2]) - a[0].min(b[0])).max(0.0);
    let h = (a[3].max(b[3]) - a[1].min(b[1])).max(0.0);
    let enclosing = w * h;
    iou - (enclosing - union) / enclosing
}

/// Boxes `[N, 4]` from `(cx, cy, w, h)` to `(x1, y1, x2, y2)`.
pub fn box_cxcywh_to_xyxy(boxes: Tensor<2>) -> Tensor<2> {
    let [c, s] = halves(boxes);
    let half = s.mul_scalar(0.5);
    Tensor::cat(vec![c.clone() - half.clone(), c + half], 1)
}

/// Boxes `[N, 4]` from `(x1, y1, x2, y2)` to `(cx, cy, w, h)`.
pub fn box_xyxy_to_cxcywh(boxes: Tensor<2>) -> Tensor<2> {
    let [p1, p2] = halves(boxes);
    Tensor::cat(vec![(p1.clone() + p2.clone()).mul_scalar(0.5), p2 - p1], 1)
}

/// The first and second coordinate pairs `[N, 2]` of boxes `[N, 4]`.
fn halves(boxes: Tensor<2>) -> [Tensor<2>; 2] {
    [boxes.clone().narrow(1, 0, 2), boxes.narrow(1, 2, 2)]
}

/// The columns `x1, y1, x2, y2`, each `[N, 1]`.
fn columns(boxes: Tensor<2>) -> [Tensor<2>; 4] {
    core::array::from_fn(|i| boxes.clone().narrow(1, i, 1))
}

/// IoU, union and enclosing-box areas of boxes broadcast against each other (each column
/// `[N, 1]` against `[1, M]` gives `[N, M]`; `[N, 1]` against `[N, 1]` gives `[N, 1]`).
fn giou_parts(a: [Tensor<2>; 4], b: [Tensor<2>; 4]) -> Tensor<2> {
    let [ax1, ay1, ax2, ay2] = a;
    let [bx1, by1, bx2, by2] = b;
    let area_a = (ax2.clone() - ax1.clone()) * (ay2.clone() - ay1.clone());
    let area_b = (bx2.clone() - bx1.clone()) * (by2.clone() - by1.clone());
    let inter_w =
        (ax2.clone().min_pair(bx2.clone()) - ax1.clone().max_pair(bx1.clone())).clamp_min(0.0);
    let inter_h =
        (ay2.clone().min_pair(by2.clone()) - ay1.clone().max_pair(by1.clone())).clamp_min(0.0);
    let inter = inter_w * inter_h;
    let union = area_a + area_b - inter.clone();
    let iou = inter / union.clone();
    let enc_w = (ax2.max_pair(bx2) - ax1.min_pair(bx1)).clamp_min(0.0);
    let enc_h = (ay2.max_pair(by2) - ay1.min_pair(by1)).clamp_min(0.0);
    let enclosing = enc_w * enc_h;
    iou - (enclosing.clone() - union) / enclosing
}

/// Pairwise generalized IoU of `(x1, y1, x2, y2)` boxes `a: [N, 4]` and `b: [M, 4]`: `[N, M]`.
pub fn generalized_box_iou(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    let [n, m] = [a.dims()[0], b.dims()[0]];
    let a = columns(a).map(|c| c.expand([n, m]));
    let b = columns(b).map(|c| c.reshape([1, m]).expand([n, m]));
    giou_parts(a, b)
}

/// Generalized IoU of matched pairs of `(x1, y1, x2, y2)` boxes `a, b: [N, 4]`: `[N]`.
pub fn generalized_box_iou_aligned(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    let n = a.dims()[0];
    giou_parts(columns(a), columns(b)).reshape([n])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }

    #[test]
    fn conversions_round_trip() {
        let b = [0.4, 0.5, 0.2, 0.6];
        let xyxy = cxcywh_to_xyxy(b);
        for (x, y) in xyxy.iter().zip([0.3, 0.2, 0.5, 0.8]) {
            close(*x, y);
        }
        for (x, y) in xyxy_to_cxcywh(xyxy).iter().zip(b) {
            close(*x, y);
        }
    }

    /// Hand-derived: unit squares offset by half a side overlap in 1/2, union 3/2,
    /// enclosing box 3/2 x 1: IoU = 1/3, GIoU = 1/3 − 0 = 1/3; offset diagonally by 1/2:
    /// intersection 1/4, union 7/4, enclosing 9/4: IoU = 1/7, GIoU = 1/7 − (1/2)/(9/4) = 1/7 − 2/9.
    #[test]
    fn hand_derived_giou() {
        let a = [0.0, 0.0, 1.0, 1.0];
        close(giou(a, a), 1.0);
        close(iou_union(a, [0.5, 0.0, 1.5, 1.0]).0, 1.0 / 3.0);
        close(giou(a, [0.5, 0.0, 1.5, 1.0]), 1.0 / 3.0);
        close(giou(a, [0.5, 0.5, 1.5, 1.5]), 1.0 / 7.0 - 2.0 / 9.0);
        // Disjoint, touching corners: IoU 0, union 2, enclosing 4: GIoU = −1/2.
        close(giou(a, [1.0, 1.0, 2.0, 2.0]), -0.5);
        // Far apart: GIoU → −1.
        assert!(giou(a, [100.0, 100.0, 101.0, 101.0]) < -0.999);
    }
}
