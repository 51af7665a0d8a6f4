//! Contrastive denoising (DINO §3.2, the reference `prepare_for_cdn`).
//!
//! In training the decoder also gets noised copies of the ground truth, in `groups` groups
//! of `2·max_gt` queries (layout: [`DnMeta`]). For a box with corners `(x1, y1, x2, y2)` and
//! size `(w, h)` every corner moves by `s · r · λ · (w/2, h/2)` with a random sign `s`,
//! `λ = box_noise_scale` and `r ~ U[0, 1)` for the **positive** copy (to be reconstructed) or
//! `r ~ U[1, 2)` for the **negative** one (to be rejected as "no object"); the result is
//! clamped to `0..1`. The label is replaced by a random class with probability
//! `label_noise_ratio / 2`. Content query = `Embedding(K_c, d)` of the (noised) label,
//! reference = `σ⁻¹(noised box)`; padding slots (objects `i >= num_gt[b]`) get zero content
//! and the reference `0` (box `(½, ½, ½, ½)`).
//!
//! The self-attention mask (`true` = may not attend) of the `N_dn + Q` decoder queries keeps
//! the matching queries from seeing any denoising query (the ground truth would leak into
//! them) and every denoising group from seeing the other groups.

use burn::nn::{Embedding, EmbeddingConfig};
use burn::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::output::{DnMeta, ImageTargets};
use crate::position::inverse_sigmoid_f32;

/// Configuration of the [`Denoising`] query generator.
#[derive(Config, Debug)]
pub struct DenoisingConfig {
    /// Model width `d`.
    pub d_model: usize,
    /// Object classes `K_c`.
    pub num_classes: usize,
    /// Budget of denoising queries: `groups = max(1, dn_number / (2·max_gt))`; `0` disables.
    pub dn_number: usize,
    /// Label noise: a label is resampled with probability `label_noise_ratio / 2`.
    pub label_noise_ratio: f32,
    /// Box noise scale `λ`.
    pub box_noise_scale: f32,
}

impl DenoisingConfig {
    /// Builds the generator (its label embedding) on `device`.
    pub fn init(&self, device: &Device) -> Denoising {
        Denoising {
            label_embed: EmbeddingConfig::new(self.num_classes, self.d_model).init(device),
            num_classes: self.num_classes,
            dn_number: self.dn_number,
            label_noise_ratio: self.label_noise_ratio,
            box_noise_scale: self.box_noise_scale,
        }
    }
}

/// The denoising queries of a batch.
#[derive(Debug, Clone)]
pub struct DnQueries {
    /// `[B, N_dn, d]` content queries (label embeddings; zero in padding slots).
    pub content: Tensor<3>,
    /// `[B, N_dn, 4]` reference boxes in inverse-sigmoid space (constants).
    pub reference_unsig: Tensor<3>,
    /// The layout.
    pub meta: DnMeta,
}

/// The host-side noised ground truth, `N_dn` slots per image, see [`noised_targets`].
#[derive(Debug, Clone, PartialEq)]
pub struct NoisedTargets {
    /// The layout.
    pub meta: DnMeta,
    /// `[B · N_dn]` (noised) labels; `None` in padding slots.
    pub labels: Vec<Option<usize>>,
    /// `[B · N_dn]` noised boxes `(cx, cy, w, h)`; `(½, ½, ½, ½)` in padding slots.
    pub boxes: Vec<[f32; 4]>,
}

/// Contrastive denoising query generator, see the [module docs](self).
#[derive(Module, Debug)]
pub struct Denoising {
    label_embed: Embedding,
    num_classes: usize,
    dn_number: usize,
    label_noise_ratio: f32,
    box_noise_scale: f32,
}

impl Denoising {
    /// The denoising queries for `targets` (one per image), noised from `seed`; `None` when
    /// denoising is disabled or no image has a non-ignored object.
    pub fn forward(
        &self,
        targets: &[ImageTargets],
        seed: u64,
        device: &Device,
    ) -> Option<DnQueries> {
        let noised = noised_targets(
            targets,
            self.dn_number,
            self.num_classes,
            self.label_noise_ratio,
            self.box_noise_scale,
            seed,
        )?;
        let b = targets.len();
        let n = noised.meta.num_queries();
        let d = self.label_embed.weight.dims()[1];
        let labels: Vec<i64> = noised
            .labels
            .iter()
            .map(|l| l.unwrap_or(0) as i64)
            .collect();
        let keep: Vec<f32> = noised
            .labels
            .iter()
            .map(|l| if l.is_some() { 1.0 } else { 0.0 })
            .collect();
        let labels = Tensor::<2, Int>::from_data(TensorData::new(labels, [b, n]), device);
        let keep = Tensor::<3>::from_data(TensorData::new(keep, [b, n, 1]), device);
        let content = self.label_embed.forward(labels) * keep.expand([b, n, d]);
        let reference: Vec<f32> = noised
            .boxes
            .iter()
            .zip(&noised.labels)
            .flat_map(|(bx, l)| match l {
                Some(_) => bx.map(inverse_sigmoid_f32),
                None => [0.0; 4],
            })
            .collect();
        Some(DnQueries {
            content,
            reference_unsig: Tensor::from_data(TensorData::new(reference, [b, n, 4]), device),
            meta: noised.meta,
        })
    }
}

#[cfg(test)]
impl Denoising {
    /// The same generator with another query budget (tests of the group mask).
    pub(crate) fn set_dn_number(&mut self, dn_number: usize) {
        self.dn_number = dn_number;
    }
}

/// The noised ground truth of [`Denoising`] on the host: deterministic in `seed`
/// (ChaCha8). `None` when `dn_number == 0` or no image has a non-ignored object.
pub fn noised_targets(
    targets: &[ImageTargets],
    dn_number: usize,
    num_classes: usize,
    label_noise_ratio: f32,
    box_noise_scale: f32,
    seed: u64,
) -> Option<NoisedTargets> {
    let objects: Vec<Vec<(usize, [f32; 4])>> = targets
        .iter()
        .map(|t| {
            (0..t.len())
                .filter(|&i| !t.ignore.get(i).copied().unwrap_or(false))
                .map(|i| (t.labels[i], t.boxes[i]))
                .collect()
        })
        .collect();
    let max_gt = objects.iter().map(Vec::len).max().unwrap_or(0);
    if dn_number == 0 || max_gt == 0 {
        return None;
    }
    let meta = DnMeta {
        groups: (dn_number / (2 * max_gt)).max(1),
        max_gt,
        num_gt: objects.iter().map(Vec::len).collect(),
    };
    let n = meta.num_queries();
    let mut labels = vec![None; targets.len() * n];
    let mut boxes = vec![[0.5f32; 4]; targets.len() * n];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let label_p = label_noise_ratio * 0.5;
    for g in 0..meta.groups {
        for (b, objs) in objects.iter().enumerate() {
            for (i, &(label, bx)) in objs.iter().enumerate() {
                for negative in [false, true] {
                    let slot = b * n + g * meta.group_size() + usize::from(negative) * max_gt + i;
                    let noisy_label = if label_p > 0.0 && rng.random::<f32>() < label_p {
                        rng.random_range(0..num_classes)
                    } else {
                        label
                    };
                    labels[slot] = Some(noisy_label);
                    boxes[slot] = noise_box(bx, negative, box_noise_scale, &mut rng);
                }
            }
        }
    }
    Some(NoisedTargets {
        meta,
        labels,
        boxes,
    })
}

/// One noised copy of `(cx, cy, w, h)`: corners moved by `±r·λ·(w/2, h/2)`, `r ~ U[0, 1)`
/// (positive) or `U[1, 2)` (negative), clamped to `0..1`.
fn noise_box(bx: [f32; 4], negative: bool, scale: f32, rng: &mut ChaCha8Rng) -> [f32; 4] {
    let [cx, cy, w, h] = bx;
    let corners = [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0];
    let half = [w / 2.0, h / 2.0, w / 2.0, h / 2.0];
    let mut moved = [0.0f32; 4];
    for k in 0..4 {
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let part = rng.random::<f32>() + if negative { 1.0 } else { 0.0 };
        moved[k] = (corners[k] + sign * part * half[k] * scale).clamp(0.0, 1.0);
    }
    let [x1, y1, x2, y2] = moved;
    [(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1]
}

/// `[(N_dn + Q)²]` row-major self-attention mask of the decoder (`true` = may not attend):
/// the `Q` matching queries (after the `N_dn` denoising ones) cannot see the denoising
/// queries, a denoising group cannot see the other groups; the denoising queries see the
/// matching ones (as in DINO).
pub fn attention_mask(meta: &DnMeta, num_matching: usize) -> Vec<bool> {
    let n = meta.num_queries();
    let t = n + num_matching;
    let gs = meta.group_size();
    let mut mask = vec![false; t * t];
    for row in 0..t {
        for col in 0..n {
            mask[row * t + col] = row >= n || row / gs != col / gs;
        }
    }
    mask
}

#[cfg(test)]
mod tests {
    use super::*;

    fn targets() -> Vec<ImageTargets> {
        vec![
            ImageTargets {
                labels: vec![0, 2, 1],
                boxes: vec![
                    [0.3, 0.4, 0.1, 0.2],
                    [0.6, 0.5, 0.2, 0.1],
                    [0.5, 0.5, 0.1, 0.1],
                ],
                boxes3d: vec![[0.0; 11]; 3],
                ignore: vec![false, true, false],
            },
            ImageTargets {
                labels: vec![1],
                boxes: vec![[0.5, 0.6, 0.08, 0.12]],
                boxes3d: vec![[0.0; 11]],
                ignore: vec![false],
            },
        ]
    }

    fn corners(b: [f32; 4]) -> [f32; 4] {
        [
            b[0] - b[2] / 2.0,
            b[1] - b[3] / 2.0,
            b[0] + b[2] / 2.0,
            b[1] + b[3] / 2.0,
        ]
    }

    #[test]
    fn layout_follows_dn_meta() {
        let t = targets();
        let nt = noised_targets(&t, 10, 3, 0.0, 1.0, 1).unwrap();
        assert_eq!(
            nt.meta,
            DnMeta {
                groups: 2,
                max_gt: 2,
                num_gt: vec![2, 1]
            }
        );
        let n = nt.meta.num_queries();
        assert_eq!(n, 8);
        // Without label noise every used slot carries its object's label: image 0 uses
        // objects 0 and 2 (1 is ignored), image 1 one object and a padding slot per half.
        for g in 0..2 {
            for half in 0..2 {
                let base = g * 4 + half * 2;
                assert_eq!(nt.labels[base], Some(0));
                assert_eq!(nt.labels[base + 1], Some(1));
                assert_eq!(nt.labels[n + base], Some(1));
                assert_eq!(nt.labels[n + base + 1], None);
                assert_eq!(nt.boxes[n + base + 1], [0.5; 4]);
            }
        }
        assert!(noised_targets(&t, 0, 3, 0.5, 1.0, 1).is_none());
        let empty = vec![ImageTargets::default(); 2];
        assert!(noised_targets(&empty, 100, 3, 0.5, 1.0, 1).is_none());
        // Few queries: still one group.
        assert_eq!(
            noised_targets(&t, 2, 3, 0.5, 1.0, 1).unwrap().meta.groups,
            1
        );
    }

    #[test]
    fn positives_stay_inside_the_noise_bound_negatives_leave_it() {
        let t = targets();
        let scale = 0.8;
        let nt = noised_targets(&t, 200, 3, 0.0, scale, 5).unwrap();
        let n = nt.meta.num_queries();
        let mut checked = 0;
        for (b, objs) in [vec![0usize, 2], vec![0]].iter().enumerate() {
            for g in 0..nt.meta.groups {
                for (i, &o) in objs.iter().enumerate() {
                    let gt = t[b].boxes[o];
                    let c = corners(gt);
                    let bound = [gt[2], gt[3], gt[2], gt[3]].map(|s| s / 2.0 * scale);
                    let base = b * n + g * nt.meta.group_size();
                    let pos = corners(nt.boxes[base + i]);
                    let neg = corners(nt.boxes[base + nt.meta.max_gt + i]);
                    for k in 0..4 {
                        assert!(
                            (pos[k] - c[k]).abs() < bound[k] + 1e-6,
                            "positive {pos:?} vs {c:?}"
                        );
                        // No box here is near the image border, so nothing is clamped and
                        // every negative corner is outside the positive bound.
                        assert!((neg[k] - c[k]).abs() >= bound[k] - 1e-6, "negative {neg:?}");
                        assert!((neg[k] - c[k]).abs() < 2.0 * bound[k] + 1e-6);
                    }
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, nt.meta.groups * 3);
    }

    #[test]
    fn noise_is_seeded() {
        let t = targets();
        let a = noised_targets(&t, 20, 3, 0.5, 1.0, 3).unwrap();
        let b = noised_targets(&t, 20, 3, 0.5, 1.0, 3).unwrap();
        let c = noised_targets(&t, 20, 3, 0.5, 1.0, 4).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.boxes, c.boxes);
    }

    #[test]
    fn label_noise_resamples_about_half_the_ratio() {
        let t = vec![ImageTargets {
            labels: vec![0; 50],
            boxes: vec![[0.5, 0.5, 0.2, 0.2]; 50],
            boxes3d: vec![[0.0; 11]; 50],
            ignore: vec![false; 50],
        }];
        // 20 groups · 100 slots; changed w.p. 0.5 · 0.5 · 2/3 (a random class may be 0).
        let nt = noised_targets(&t, 2000, 3, 0.5, 1.0, 9).unwrap();
        let changed = nt.labels.iter().filter(|l| **l != Some(0)).count() as f32;
        let rate = changed / nt.labels.len() as f32;
        assert!((rate - 0.25 * 2.0 / 3.0).abs() < 0.03, "{rate}");
    }

    #[test]
    fn mask_hides_dn_from_matching_and_groups_from_each_other() {
        let meta = DnMeta {
            groups: 2,
            max_gt: 1,
            num_gt: vec![1],
        };
        let m = attention_mask(&meta, 2);
        let x = true;
        let o = false;
        #[rustfmt::skip]
        let want = vec![
            o, o, x, x, o, o,
            o, o, x, x, o, o,
            x, x, o, o, o, o,
            x, x, o, o, o, o,
            x, x, x, x, o, o,
            x, x, x, x, o, o,
        ];
        assert_eq!(m, want);
    }
}
