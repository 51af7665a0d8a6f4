//! Dense one-to-many auxiliary supervision (training only; no cost at inference).
//!
//! The set-prediction head matches each object to one query, so a batch of a few objects gives
//! few positives; and with LiDAR in the fused map the image branch gets almost no gradient of
//! its own. A CenterNet-style head on a stride-8 map predicts, at every cell, a heatmap per
//! class and, at the cell of an object's 2D box centre, the sub-cell offset of that centre,
//! the box's log size and the object's log depth. One head sits on the fused stride-8 map,
//! one on the camera's stride-8 features before fusion (so the camera learns to localize
//! and range objects by itself, whatever the LiDAR gives).
//!
//! Targets per object (non-ignored): a Gaussian peak at its centre cell `(⌊cx/8⌋, ⌊cy/8⌋)`
//! with `σ = max(0.5, size / 6)` cells per axis (the heatmap is the maximum over objects, 1
//! at each centre cell); regression `[cx/8 − ⌊cx/8⌋, cy/8 − ⌊cy/8⌋, ln(w/8), ln(h/8),
//! ln(z / depth_prior)]` at the centre cell (the first object wins a shared cell). Ignored
//! objects' boxes are left out of the heatmap loss.
//!
//! Losses (CenterNet): the penalty-reduced focal loss `−Σ (1−p)² ln p` at centre cells,
//! `−Σ (1−y)⁴ p² ln(1−p)` elsewhere, over the number of centres; L1 of the regression at the
//! centres over their number.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{PaddingConfig2d, Relu};
use burn::prelude::*;
use burn::tensor::activation::log_sigmoid;
use stalefusion_dino::ImageTargets;
use stalefusion_kernels::conv::conv2d;

/// Values regressed per centre cell: offset x, offset y, ln w, ln h, ln depth.
pub const DENSE_REG: usize = 5;
/// Initial heatmap bias: `σ(b) = 0.1`, so the many background cells start with a small loss
/// (CenterNet's −2.19).
const HEAT_BIAS: f32 = -2.19;

/// The dense auxiliary heads of a detector.
#[derive(Config, Debug)]
pub struct DenseAuxConfig {
    /// Loss weight of the head on the fused stride-8 map; 0: no such head.
    #[config(default = 1.0)]
    pub fused_weight: f32,
    /// Loss weight of the head on the camera's stride-8 features; 0: no such head.
    #[config(default = 1.0)]
    pub camera_weight: f32,
    /// Channels of each head's 3x3 convolution.
    #[config(default = 64)]
    pub hidden: usize,
    /// Depth the log-depth target is relative to, metres.
    #[config(default = 40.0)]
    pub depth_prior_m: f32,
}

/// A dense head: `3x3 conv → ReLU → (1x1 heatmap, 1x1 regression)`.
#[derive(Module, Debug)]
pub struct DenseAuxHead {
    conv: Conv2d,
    activation: Relu,
    heat: Conv2d,
    reg: Conv2d,
    /// Weight of this head's losses in the total.
    weight: f32,
    /// [`DenseAuxConfig::depth_prior_m`].
    depth_prior_m: f32,
}

impl DenseAuxConfig {
    /// A head over `channels`-channel maps for `classes` classes, its losses weighted by
    /// `weight`.
    pub fn init_head(
        &self,
        channels: usize,
        classes: usize,
        weight: f32,
        device: &Device,
    ) -> DenseAuxHead {
        let mut heat = Conv2dConfig::new([self.hidden, classes], [1, 1]).init(device);
        heat.bias = Some(Param::from_tensor(Tensor::full(
            [classes],
            HEAT_BIAS,
            device,
        )));
        DenseAuxHead {
            conv: Conv2dConfig::new([channels, self.hidden], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device),
            activation: Relu::new(),
            heat,
            reg: Conv2dConfig::new([self.hidden, DENSE_REG], [1, 1]).init(device),
            weight,
            depth_prior_m: self.depth_prior_m,
        }
    }
}

impl DenseAuxHead {
    /// Heatmap logits `[B, K, H, W]` and regression `[B, 5, H, W]` of a `[B, C, H, W]` map.
    pub fn forward(&self, x: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let h = self.activation.forward(conv2d(&self.conv, x));
        (conv2d(&self.heat, h.clone()), conv2d(&self.reg, h))
    }

    /// The focal and regression losses of the map `x` against `targets` of images of
    /// `image_size = (width, height)` pixels, and this head's weight.
    pub fn losses(
        &self,
        x: Tensor<4>,
        targets: &[ImageTargets],
        image_size: (usize, usize),
    ) -> (Tensor<1>, Tensor<1>, f32) {
        let (heat, reg) = self.forward(x);
        let [_, k, gh, gw] = heat.dims();
        let t = dense_targets(targets, k, (gh, gw), image_size, self.depth_prior_m);
        let (focal, l1) = dense_losses(heat, reg, &t);
        (focal, l1, self.weight)
    }
}

/// The dense targets of a batch on a `grid = (H, W)` stride-`stride` map (host arrays).
#[derive(Debug, Clone, PartialEq)]
pub struct DenseTargets {
    /// `[B, K, H, W]` Gaussian heatmap, 1 at every centre cell.
    pub heat: Vec<f32>,
    /// `[B, 1, H, W]`: 0 inside ignored objects' boxes (away from any centre), else 1.
    pub weight: Vec<f32>,
    /// Flat index `b·H·W + y·W + x` of every centre cell.
    pub centres: Vec<usize>,
    /// `[centres, 5]` regression targets.
    pub reg: Vec<f32>,
}

/// Builds the [`DenseTargets`] of `targets` (normalized `(cx, cy, w, h)` boxes) for images of
/// `image_size = (width, height)` pixels.
pub fn dense_targets(
    targets: &[ImageTargets],
    classes: usize,
    grid: (usize, usize),
    image_size: (usize, usize),
    depth_prior_m: f32,
) -> DenseTargets {
    let (gh, gw) = grid;
    let (iw, ih) = (image_size.0 as f32, image_size.1 as f32);
    // Cells per pixel along each axis.
    let (sx, sy) = (gw as f32 / iw, gh as f32 / ih);
    let b = targets.len();
    let mut heat = vec![0.0f32; b * classes * gh * gw];
    let mut weight = vec![1.0f32; b * gh * gw];
    let mut centres = Vec::new();
    let mut reg = Vec::new();
    for (bi, t) in targets.iter().enumerate() {
        let mut taken = std::collections::HashSet::new();
        for i in 0..t.len() {
            let [cx, cy, w, h] = t.boxes[i];
            // In cells.
            let (cx, cy, w, h) = (cx * iw * sx, cy * ih * sy, w * iw * sx, h * ih * sy);
            if !(cx.is_finite() && cy.is_finite() && w > 0.0 && h > 0.0) {
                continue;
            }
            let x0 = (cx.floor() as isize).clamp(0, gw as isize - 1) as usize;
            let y0 = (cy.floor() as isize).clamp(0, gh as isize - 1) as usize;
            if t.ignore.get(i).copied().unwrap_or(false) {
                let xs = ((cx - w / 2.0).floor().max(0.0) as usize)
                    ..=((cx + w / 2.0) as usize).min(gw - 1);
                for y in ((cy - h / 2.0).floor().max(0.0) as usize)
                    ..=((cy + h / 2.0) as usize).min(gh - 1)
                {
                    for x in xs.clone() {
                        weight[(bi * gh + y) * gw + x] = 0.0;
                    }
                }
                continue;
            }
            let k = t.labels[i].min(classes - 1);
            let (sigx, sigy) = ((w / 6.0).max(0.5), (h / 6.0).max(0.5));
            // The Gaussian to 3 σ around the centre cell.
            let (rx, ry) = ((3.0 * sigx).ceil() as isize, (3.0 * sigy).ceil() as isize);
            for dy in -ry..=ry {
                for dx in -rx..=rx {
                    let (x, y) = (x0 as isize + dx, y0 as isize + dy);
                    if x < 0 || y < 0 || x >= gw as isize || y >= gh as isize {
                        continue;
                    }
                    let g = (-((dx * dx) as f32) / (2.0 * sigx * sigx)
                        - ((dy * dy) as f32) / (2.0 * sigy * sigy))
                        .exp();
                    let cell = &mut heat[((bi * classes + k) * gh + y as usize) * gw + x as usize];
                    *cell = cell.max(g);
                }
            }
            let flat = (bi * gh + y0) * gw + x0;
            if taken.insert(flat) {
                let z = t.boxes3d[i][2].max(0.1);
                centres.push(flat);
                reg.extend_from_slice(&[
                    cx - x0 as f32,
                    cy - y0 as f32,
                    w.ln(),
                    h.ln(),
                    (z / depth_prior_m).ln(),
                ]);
            }
        }
    }
    // A centre always counts, even inside another object's ignored box.
    for &flat in &centres {
        weight[flat] = 1.0;
    }
    DenseTargets {
        heat,
        weight,
        centres,
        reg,
    }
}

/// The heatmap focal loss and the regression L1 of one head's outputs against `t`, each
/// normalized by the number of centres (at least 1); `[1]` each.
pub fn dense_losses(
    heat_logits: Tensor<4>,
    reg: Tensor<4>,
    t: &DenseTargets,
) -> (Tensor<1>, Tensor<1>) {
    let [b, k, h, w] = heat_logits.dims();
    let device = heat_logits.device();
    let n = t.centres.len().max(1) as f32;
    let y = Tensor::<4>::from_data(TensorData::new(t.heat.clone(), [b, k, h, w]), &device);
    let weight = Tensor::<4>::from_data(TensorData::new(t.weight.clone(), [b, 1, h, w]), &device);
    let pos = y.clone().greater_equal_elem(1.0).float();
    let log_p = log_sigmoid(heat_logits.clone());
    let log_q = log_sigmoid(heat_logits.neg());
    let p = log_p.clone().exp();
    let q = log_q.clone().exp();
    let pos_loss = (q.clone().powi_scalar(2) * log_p * pos.clone()).sum();
    let neg_weight =
        (y.neg().add_scalar(1.0)).powi_scalar(4) * (pos.neg().add_scalar(1.0)) * weight;
    let neg_loss = (p.powi_scalar(2) * log_q * neg_weight).sum();
    let focal = (pos_loss + neg_loss).neg().div_scalar(n);
    let reg_loss = if t.centres.is_empty() {
        Tensor::zeros([1], &device)
    } else {
        let idx: Vec<i64> = t.centres.iter().map(|&c| c as i64).collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [t.centres.len()]), &device);
        let pred = reg
            .permute([0, 2, 3, 1])
            .reshape([b * h * w, DENSE_REG])
            .select(0, idx);
        let want = Tensor::<2>::from_data(
            TensorData::new(t.reg.clone(), [t.centres.len(), DENSE_REG]),
            &device,
        );
        (pred - want).abs().sum().div_scalar(n)
    };
    (focal.reshape([1]), reg_loss.reshape([1]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_car(ignore_second: bool) -> Vec<ImageTargets> {
        // A 64 x 32 image, stride 8: an 8 x 4 grid. A car centred at pixel (20, 12), 16 x 8
        // pixels, 20 m away; a second object in the corner.
        vec![ImageTargets {
            labels: vec![0, 2],
            boxes: vec![
                [20.0 / 64.0, 12.0 / 32.0, 16.0 / 64.0, 8.0 / 32.0],
                [60.0 / 64.0, 28.0 / 32.0, 8.0 / 64.0, 8.0 / 32.0],
            ],
            boxes3d: vec![
                [0.0, 0.0, 20.0, 4.0, 2.0, 1.5, 0.0, 1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 10.0, 1.0, 1.0, 1.8, 0.0, 1.0, 0.0, 0.0, 0.0],
            ],
            ignore: vec![false, ignore_second],
        }]
    }

    #[test]
    fn targets_peak_at_the_centre_cell_with_known_regression() {
        let t = dense_targets(&one_car(false), 3, (4, 8), (64, 32), 40.0);
        let at = |k: usize, y: usize, x: usize| t.heat[(k * 4 + y) * 8 + x];
        // Centre (20, 12) px = (2.5, 1.5) cells: peak in cell (x 2, y 1).
        assert_eq!(at(0, 1, 2), 1.0);
        // σ = max(0.5, 2/6) in x and max(0.5, 1/6) in y: one cell off is exp(-2).
        assert!((at(0, 1, 3) - (-2.0f32).exp()).abs() < 1e-6);
        assert!((at(0, 2, 2) - (-2.0f32).exp()).abs() < 1e-6);
        // Other classes stay empty but for the second object (class 2, cell (7, 3)).
        assert_eq!(at(1, 1, 2), 0.0);
        assert_eq!(at(2, 3, 7), 1.0);
        assert_eq!(t.centres, vec![8 + 2, 3 * 8 + 7]);
        let want = [0.5, 0.5, 2f32.ln(), 0.0, (0.5f32).ln()];
        for (g, w) in t.reg[..5].iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{:?}", &t.reg[..5]);
        }
        assert!(t.weight.iter().all(|&w| w == 1.0));
        // Ignored: no peak, and its box is left out of the loss.
        let t = dense_targets(&one_car(true), 3, (4, 8), (64, 32), 40.0);
        assert_eq!(t.centres.len(), 1);
        assert_eq!(t.heat[(2 * 4 + 3) * 8 + 7], 0.0);
        assert_eq!(t.weight[3 * 8 + 7], 0.0);
        assert_eq!(t.weight[8 + 2], 1.0);
    }

    #[test]
    fn losses_reward_the_right_prediction() {
        let device = Device::flex();
        let t = dense_targets(&one_car(false), 3, (4, 8), (64, 32), 40.0);
        let truth = Tensor::<4>::from_data(TensorData::new(t.heat.clone(), [1, 3, 4, 8]), &device);
        // Logits that put σ = 0.99 on the centres and 0.01 elsewhere, against flat ones.
        let good = truth
            .clone()
            .greater_equal_elem(1.0)
            .float()
            .mul_scalar(2.0 * 4.595)
            .sub_scalar(4.595);
        let flat = Tensor::<4>::zeros([1, 3, 4, 8], &device);
        let mut reg = vec![0.0f32; 5 * 32];
        for (j, &c) in t.centres.iter().enumerate() {
            for v in 0..5 {
                reg[v * 32 + c] = t.reg[j * 5 + v];
            }
        }
        let exact = Tensor::<4>::from_data(TensorData::new(reg, [1, 5, 4, 8]), &device);
        let (fg, rg) = dense_losses(good, exact, &t);
        let (ff, rf) = dense_losses(flat, Tensor::zeros([1, 5, 4, 8], &device), &t);
        let v = |x: Tensor<1>| -> f32 { x.into_scalar() };
        let (fg, rg, ff, rf) = (v(fg), v(rg), v(ff), v(rf));
        assert!(fg < 0.1 * ff, "focal {fg} vs flat {ff}");
        assert!(rg.abs() < 1e-6, "exact regression {rg}");
        // Flat regression: |target| summed over the two centres, over 2.
        let want: f32 = t.reg.iter().map(|r| r.abs()).sum::<f32>() / 2.0;
        assert!((rf - want).abs() < 1e-5, "{rf} vs {want}");
    }
}
