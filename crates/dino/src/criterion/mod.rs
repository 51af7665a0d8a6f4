//! The training criterion of DINO (Zhang et al. 2022, `SetCriterion`) with the paper's 3D head:
//! Hungarian matching, then per matched query the sigmoid focal class loss, L1 + GIoU on the
//! 2D box and L1 on the encoded 3D box ([`crate::box3d`]); the same on every auxiliary decoder
//! layer and on the encoder proposals (2D only), and the denoising loss.
//!
//! `L = Σ_sources w_class·L_class + w_bbox·L_L1 + w_giou·L_GIoU + w_3d·L_3D`
//!
//! - **Matching** runs on host values (no gradient) with [`HungarianMatcher`]; all ground-truth
//!   objects take part, ignored ones included.
//! - **Class loss**: focal loss over all queries × classes, one-hot at the matched queries'
//!   labels, zero elsewhere (no object).
//! - **Ignore**: a query matched to an ignored object takes no loss at all (neither its class
//!   row nor its boxes), so predicting an ignored object is neither rewarded nor punished.
//! - **Normalization**: sums divided by `num_boxes`, the batch's non-ignored objects (at
//!   least 1); the denoising terms by `num_boxes · groups`.
//! - **Denoising** ([`DnMeta`] layout): positive queries regress their object (class, L1,
//!   GIoU, 3D), negatives take only the class loss with an all-zero target, padding slots none.

use burn::config::Config;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::box3d;
use crate::host;
use crate::loss::{giou_loss, l1_loss, sigmoid_focal_loss};
use crate::matcher::{AssignmentError, HungarianMatcher, MatcherConfig, Predictions, Targets};
use crate::output::{BOX3_ENCODED, DinoOutput, DnMeta, HeadOutput, ImageTargets};

mod terms;
#[cfg(test)]
mod tests;

pub use terms::{LossKind, LossSource, LossTerm, LossValues, Losses};

/// Loss weights (DINO defaults: class 1, L1 5, GIoU 2), focal parameters, the matcher and which
/// auxiliary losses to add.
#[derive(Config, Debug)]
pub struct CriterionConfig {
    /// The Hungarian matcher's costs (DINO: class 2, L1 5, GIoU 2).
    #[config(default = "MatcherConfig::new()")]
    pub matcher: MatcherConfig,
    /// Weight of the focal class loss.
    #[config(default = 1.0)]
    pub weight_class: f32,
    /// Weight of the L1 loss of the normalized `(cx, cy, w, h)` boxes.
    #[config(default = 5.0)]
    pub weight_bbox: f32,
    /// Weight of the GIoU loss `1 − GIoU`.
    #[config(default = 2.0)]
    pub weight_giou: f32,
    /// Weight of the L1 loss of the encoded 3D boxes.
    #[config(default = 1.0)]
    pub weight_3d: f32,
    /// Focal α of the class loss.
    #[config(default = 0.25)]
    pub focal_alpha: f32,
    /// Focal γ of the class loss.
    #[config(default = 2.0)]
    pub focal_gamma: f32,
    /// Add the losses of every decoder layer but the last (and of their denoising queries).
    #[config(default = true)]
    pub aux_loss: bool,
    /// Add the loss of the encoder's top-K proposals.
    #[config(default = true)]
    pub encoder_loss: bool,
    /// Add the denoising loss when the output has denoising queries.
    #[config(default = true)]
    pub dn_loss: bool,
}

impl CriterionConfig {
    /// The criterion with these weights.
    pub fn init(&self) -> Criterion {
        Criterion {
            matcher: self.matcher.init(),
            matcher_2d: self.matcher.clone().with_cost_3d(0.0).init(),
            config: self.clone(),
        }
    }
}

/// Why the criterion could not be computed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CriterionError {
    /// The matching cost of an image was not finite (NaN or infinite predictions).
    #[error("matching {from} predictions of image {image} failed: {error}")]
    Matching {
        /// The predictions being matched.
        from: LossSource,
        /// The image in the batch.
        image: usize,
        /// The assignment's error.
        error: AssignmentError,
    },
}

/// DINO's set criterion with the 3D head; built by [`CriterionConfig::init`].
#[derive(Debug, Clone)]
pub struct Criterion {
    config: CriterionConfig,
    /// The configured matcher.
    matcher: HungarianMatcher,
    /// The same without the 3D cost, for predictions without a 3D head (the encoder).
    matcher_2d: HungarianMatcher,
}

/// One image's targets, prepared once per batch.
struct Image {
    labels: Vec<usize>,
    boxes: Vec<[f32; 4]>,
    /// Encoded 3D targets, row-major `[T, 11]`; `None` when the image lacks them.
    encoded3d: Option<Vec<f32>>,
    ignore: Vec<bool>,
    /// The non-ignored objects, in order (slot `i` of the denoising queries is `kept[i]`).
    kept: Vec<usize>,
}

/// The rows of one loss computation, flat indices `b · Q + q` into `[B·Q, ·]`.
#[derive(Default)]
struct Rows {
    /// Rows of the class loss and their label (`None`: the all-zero target).
    class: Vec<(usize, Option<usize>)>,
    /// Rows regressing an object, with that object's (image, index).
    matched: Vec<(usize, usize, usize)>,
}

impl Criterion {
    /// The configuration.
    pub fn config(&self) -> &CriterionConfig {
        &self.config
    }

    /// The losses of `out` against the batch's `targets` (one per image).
    ///
    /// # Panics
    /// If the matching fails (non-finite predictions, see [`Criterion::try_forward`]) or the
    /// shapes disagree with the targets.
    pub fn forward(&self, out: &DinoOutput, targets: &[ImageTargets]) -> Losses {
        self.try_forward(out, targets)
            .unwrap_or_else(|e| panic!("criterion: {e}"))
    }

    /// [`Criterion::forward`], with a failed matching (NaN or infinite predictions, e.g. a
    /// diverged run) as an error.
    ///
    /// # Panics
    /// If the output's shapes disagree with the targets (batch size, denoising layout), or a
    /// 3D head is scored against targets without 3D boxes.
    pub fn try_forward(
        &self,
        out: &DinoOutput,
        targets: &[ImageTargets],
    ) -> Result<Losses, CriterionError> {
        let images: Vec<Image> = targets.iter().map(prepare).collect();
        let count: usize = images.iter().map(|im| im.kept.len()).sum();
        let num_boxes = (count as f32).max(1.0);
        let c = &self.config;
        let mut terms = Vec::new();
        let (last, aux) = out
            .layers
            .split_last()
            .expect("criterion: no decoder layers");
        self.set_terms(last, &images, num_boxes, LossSource::Final, &mut terms)?;
        for (i, layer) in aux.iter().enumerate().filter(|_| c.aux_loss) {
            self.set_terms(layer, &images, num_boxes, LossSource::Aux(i), &mut terms)?;
        }
        if c.encoder_loss {
            let enc = LossSource::Encoder;
            self.set_terms(&out.encoder, &images, num_boxes, enc, &mut terms)?;
        }
        if let Some(dn) = out.dn.as_ref().filter(|_| c.dn_loss)
            && let Some((last, aux)) = dn.layers.split_last()
        {
            let mut add = |layer, source| {
                self.dn_terms(layer, &dn.meta, &images, num_boxes, source, &mut terms)
            };
            add(last, LossSource::Denoising);
            for (i, layer) in aux.iter().enumerate().filter(|_| c.aux_loss) {
                add(layer, LossSource::DenoisingAux(i));
            }
        }
        let total = terms
            .iter()
            .map(|t| t.value.clone().mul_scalar(self.weight(t.kind)))
            .reduce(|a, b| a + b)
            .expect("criterion: the final layer always has terms");
        Ok(Losses {
            total,
            terms,
            num_boxes,
        })
    }

    fn weight(&self, kind: LossKind) -> f32 {
        let c = &self.config;
        match kind {
            LossKind::Class => c.weight_class,
            LossKind::Bbox => c.weight_bbox,
            LossKind::Giou => c.weight_giou,
            LossKind::Box3d => c.weight_3d,
        }
    }

    /// Match `head`'s queries to the objects, then add its terms.
    fn set_terms(
        &self,
        head: &HeadOutput,
        images: &[Image],
        num_boxes: f32,
        source: LossSource,
        out: &mut Vec<LossTerm>,
    ) -> Result<(), CriterionError> {
        let [b, q, k] = head.logits.dims();
        assert_eq!(
            b,
            images.len(),
            "criterion: {source} has {b} images, targets {}",
            images.len()
        );
        let has_3d = images.iter().all(|im| im.encoded3d.is_some());
        let matcher = if self.matcher.config().cost_3d != 0.0 && head.boxes3d.is_some() && has_3d {
            &self.matcher
        } else {
            &self.matcher_2d
        };
        let use_3d = matcher.config().cost_3d != 0.0;
        let logits = host(head.logits.clone());
        let boxes: Vec<[f32; 4]> = host(head.boxes.clone())
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        let boxes3d = head
            .boxes3d
            .as_ref()
            .filter(|_| use_3d)
            .map(|t| host(t.clone()));
        let d3 = BOX3_ENCODED;
        let mut rows = Rows::default();
        for (bi, image) in images.iter().enumerate() {
            let pred = Predictions {
                logits: &logits[bi * q * k..(bi + 1) * q * k],
                num_classes: k,
                boxes: &boxes[bi * q..(bi + 1) * q],
                targets_3d: boxes3d.as_ref().map(|v| &v[bi * q * d3..(bi + 1) * q * d3]),
            };
            let gt = Targets {
                labels: &image.labels,
                boxes: &image.boxes,
                targets_3d: image.encoded3d.as_deref().filter(|_| use_3d),
            };
            let m = matcher
                .match_image(&pred, &gt)
                .map_err(|error| CriterionError::Matching {
                    from: source,
                    image: bi,
                    error,
                })?;
            let mut object_of = vec![None; q];
            for (&query, &object) in m.queries.iter().zip(&m.objects) {
                object_of[query] = Some(object);
            }
            for (query, object) in object_of.into_iter().enumerate() {
                let row = bi * q + query;
                match object {
                    Some(o) if image.ignore[o] => {}
                    Some(o) => {
                        rows.class.push((row, Some(image.labels[o])));
                        rows.matched.push((row, bi, o));
                    }
                    None => rows.class.push((row, None)),
                }
            }
        }
        self.push_terms(head, images, &rows, num_boxes, source, out);
        Ok(())
    }

    /// Add the denoising terms of one layer's denoising queries.
    fn dn_terms(
        &self,
        head: &HeadOutput,
        meta: &DnMeta,
        images: &[Image],
        num_boxes: f32,
        source: LossSource,
        out: &mut Vec<LossTerm>,
    ) {
        let [b, n, _] = head.logits.dims();
        assert_eq!(
            b,
            images.len(),
            "criterion: {source} has {b} images, targets {}",
            images.len()
        );
        assert_eq!(
            b,
            meta.num_gt.len(),
            "criterion: dn_meta.num_gt is not one per image"
        );
        assert_eq!(
            n,
            meta.num_queries(),
            "criterion: {source} has {n} queries, dn_meta says {}",
            meta.num_queries()
        );
        let mut rows = Rows::default();
        for (bi, image) in images.iter().enumerate() {
            let used = meta.num_gt[bi];
            assert!(
                used <= image.kept.len() && used <= meta.max_gt,
                "criterion: dn_meta.num_gt[{bi}] = {used}, but image {bi} has {} non-ignored objects (max_gt {})",
                image.kept.len(),
                meta.max_gt
            );
            for g in 0..meta.groups {
                let start = bi * n + g * meta.group_size();
                for (slot, &object) in image.kept[..used].iter().enumerate() {
                    let positive = start + slot;
                    rows.class.push((positive, Some(image.labels[object])));
                    rows.matched.push((positive, bi, object));
                }
                for slot in 0..used {
                    rows.class.push((start + meta.max_gt + slot, None));
                }
            }
        }
        let normalizer = num_boxes * meta.groups.max(1) as f32;
        self.push_terms(head, images, &rows, normalizer, source, out);
    }

    /// The class, box and 3D terms of `rows` of `head`, each divided by `normalizer`.
    fn push_terms(
        &self,
        head: &HeadOutput,
        images: &[Image],
        rows: &Rows,
        normalizer: f32,
        source: LossSource,
        out: &mut Vec<LossTerm>,
    ) {
        let c = &self.config;
        let [b, q, k] = head.logits.dims();
        let n = b * q;
        let device = head.logits.device();
        let zero = || Tensor::<1>::zeros([1], &device);
        let mut push = |kind, value| {
            out.push(LossTerm {
                source,
                kind,
                value,
            })
        };

        let class = if rows.class.is_empty() {
            zero()
        } else {
            let m = rows.class.len();
            let mut onehot = vec![0.0f32; m * k];
            for (i, &(_, label)) in rows.class.iter().enumerate() {
                if let Some(l) = label {
                    assert!(l < k, "criterion: label {l} is not below {k} classes");
                    onehot[i * k + l] = 1.0;
                }
            }
            let all = head.logits.clone().reshape([n, k]);
            let identity = m == n && rows.class.iter().enumerate().all(|(i, r)| r.0 == i);
            let logits = if identity {
                all
            } else {
                all.select(0, indices(rows.class.iter().map(|r| r.0), &device))
            };
            sigmoid_focal_loss(
                logits,
                floats(onehot, [m, k], &device),
                normalizer,
                c.focal_alpha,
                c.focal_gamma,
            )
        };
        push(LossKind::Class, class);

        let m = rows.matched.len();
        let idx = (m > 0).then(|| indices(rows.matched.iter().map(|r| r.0), &device));
        let (bbox, giou) = match &idx {
            None => (zero(), zero()),
            Some(idx) => {
                let pred = head.boxes.clone().reshape([n, 4]).select(0, idx.clone());
                let target: Vec<f32> = rows
                    .matched
                    .iter()
                    .flat_map(|&(_, bi, o)| images[bi].boxes[o])
                    .collect();
                let target = floats(target, [m, 4], &device);
                (
                    l1_loss(pred.clone(), target.clone(), normalizer),
                    giou_loss(pred, target, normalizer),
                )
            }
        };
        push(LossKind::Bbox, bbox);
        push(LossKind::Giou, giou);

        if let Some(pred3) = &head.boxes3d {
            let d = BOX3_ENCODED;
            let l3 = match &idx {
                None => zero(),
                Some(idx) => {
                    let target: Vec<f32> = rows
                        .matched
                        .iter()
                        .flat_map(|&(_, bi, o)| {
                            let enc = images[bi].encoded3d.as_ref().unwrap_or_else(|| {
                                panic!(
                                    "criterion: {source} predicts 3D boxes, but the targets of \
                                     image {bi} have no 3D box per object"
                                )
                            });
                            enc[o * d..(o + 1) * d].to_vec()
                        })
                        .collect();
                    let pred = pred3.clone().reshape([n, d]).select(0, idx.clone());
                    l1_loss(pred, floats(target, [m, d], &device), normalizer)
                }
            };
            push(LossKind::Box3d, l3);
        }
    }
}

/// Checks one image's targets and encodes its 3D boxes. A missing `ignore` entry counts as
/// not ignored; 3D targets count as absent unless there is one per object.
fn prepare(t: &ImageTargets) -> Image {
    let n = t.labels.len();
    assert_eq!(t.boxes.len(), n, "criterion: one 2D box per label");
    let ignore: Vec<bool> = (0..n)
        .map(|i| t.ignore.get(i).copied().unwrap_or(false))
        .collect();
    let encoded3d =
        (t.boxes3d.len() == n).then(|| t.boxes3d.iter().flat_map(|b| box3d::encode(*b)).collect());
    Image {
        labels: t.labels.clone(),
        boxes: t.boxes.clone(),
        encoded3d,
        kept: (0..n).filter(|&i| !ignore[i]).collect(),
        ignore,
    }
}

/// A tensor's values on the host (detached), as `f32`.
fn floats<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn indices(rows: impl Iterator<Item = usize>, device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = rows.map(|r| r as i64).collect();
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}
