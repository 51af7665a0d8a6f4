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

use std::fmt;

use burn::config::Config;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::box3d;
use crate::loss::{giou_loss, l1_loss, sigmoid_focal_loss};
use crate::matcher::{AssignmentError, HungarianMatcher, MatcherConfig, Predictions, Targets};
use crate::output::{BOX3_ENCODED, DinoOutput, DnMeta, HeadOutput, ImageTargets};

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

/// Which predictions a loss term comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LossSource {
    /// The last decoder layer.
    Final,
    /// Decoder layer `i` (of all but the last).
    Aux(usize),
    /// The encoder's top-K proposals.
    Encoder,
    /// The denoising queries of the last decoder layer.
    Denoising,
    /// The denoising queries of decoder layer `i` (of all but the last).
    DenoisingAux(usize),
    /// A dense one-to-many auxiliary head on the fused stride-8 map (training only).
    DenseFused,
    /// A dense one-to-many auxiliary head on the camera's own stride-8 features.
    DenseCamera,
}

impl fmt::Display for LossSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LossSource::Final => f.write_str("final"),
            LossSource::Aux(i) => write!(f, "aux{i}"),
            LossSource::Encoder => f.write_str("enc"),
            LossSource::Denoising => f.write_str("dn"),
            LossSource::DenoisingAux(i) => write!(f, "dn_aux{i}"),
            LossSource::DenseFused => f.write_str("dense"),
            LossSource::DenseCamera => f.write_str("dense_cam"),
        }
    }
}

/// What a loss term measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LossKind {
    /// Sigmoid focal class loss.
    Class,
    /// L1 of the 2D boxes.
    Bbox,
    /// `1 − GIoU` of the 2D boxes.
    Giou,
    /// L1 of the encoded 3D boxes.
    Box3d,
}

impl fmt::Display for LossKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LossKind::Class => "class",
            LossKind::Bbox => "bbox",
            LossKind::Giou => "giou",
            LossKind::Box3d => "3d",
        })
    }
}

/// One unweighted loss term, `[1]`.
#[derive(Debug, Clone)]
pub struct LossTerm {
    /// The predictions it scores.
    pub source: LossSource,
    /// What it measures.
    pub kind: LossKind,
    /// Its (normalized, unweighted) value.
    pub value: Tensor<1>,
}

impl LossTerm {
    /// The name used in logs, `source/kind` (e.g. `final/class`, `aux0/giou`, `dn/3d`).
    pub fn name(&self) -> String {
        format!("{}/{}", self.source, self.kind)
    }
}

/// The criterion's result: the weighted total to minimize and the terms it sums.
#[derive(Debug, Clone)]
pub struct Losses {
    /// `Σ weight(kind) · term`, `[1]`.
    pub total: Tensor<1>,
    /// Every unweighted term, in the order final, aux, enc, dn, dn aux.
    pub terms: Vec<LossTerm>,
    /// The normalizer `num_boxes`: non-ignored objects in the batch, at least 1.
    pub num_boxes: f32,
}

/// Host values of [`Losses`], for logging.
#[derive(Debug, Clone, PartialEq)]
pub struct LossValues {
    /// The weighted total.
    pub total: f32,
    /// `(name, value)` of each unweighted term, see [`LossTerm::name`].
    pub terms: Vec<(String, f32)>,
}

impl LossValues {
    /// The value of the term called `name`.
    pub fn get(&self, name: &str) -> Option<f32> {
        self.terms.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
    }
}

impl Losses {
    /// The term of `source` and `kind`, if computed.
    pub fn get(&self, source: LossSource, kind: LossKind) -> Option<&Tensor<1>> {
        self.terms
            .iter()
            .find(|t| t.source == source && t.kind == kind)
            .map(|t| &t.value)
    }

    /// All values on the host (one read-back).
    pub fn values(&self) -> LossValues {
        let mut all = vec![self.total.clone().detach()];
        all.extend(self.terms.iter().map(|t| t.value.clone().detach()));
        let v = host(Tensor::cat(all, 0));
        LossValues {
            total: v[0],
            terms: self
                .terms
                .iter()
                .map(|t| t.name())
                .zip(v[1..].iter().copied())
                .collect(),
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
fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.detach()
        .into_data()
        .try_into_vec_as::<f32>()
        .expect("criterion: float tensor values")
}

fn floats<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn indices(rows: impl Iterator<Item = usize>, device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = rows.map(|r| r as i64).collect();
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::DnOutput;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const K: usize = 3;
    const D3: usize = BOX3_ENCODED;

    /// Host values of one [`HeadOutput`], `[B, Q, ·]` row-major.
    #[derive(Clone)]
    struct Head {
        q: usize,
        logits: Vec<f32>,
        boxes: Vec<f32>,
        boxes3d: Option<Vec<f32>>,
    }

    impl Head {
        /// Every query confidently predicts nothing, all at the same small box.
        fn background(b: usize, q: usize, with_3d: bool) -> Self {
            Head {
                q,
                logits: vec![-20.0; b * q * K],
                boxes: [0.9, 0.9, 0.05, 0.05].repeat(b * q),
                boxes3d: with_3d.then(|| vec![0.0; b * q * D3]),
            }
        }

        /// Random predictions (logits in `-3..3`, boxes inside the image).
        fn random(b: usize, q: usize, with_3d: bool, seed: u64) -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut h = Head::background(b, q, with_3d);
            for v in &mut h.logits {
                *v = rng.random_range(-3.0..3.0);
            }
            for row in h.boxes.chunks_exact_mut(4) {
                row[0] = rng.random_range(0.2..0.8);
                row[1] = rng.random_range(0.2..0.8);
                row[2] = rng.random_range(0.05..0.3);
                row[3] = rng.random_range(0.05..0.3);
            }
            for v in h.boxes3d.iter_mut().flatten() {
                *v = rng.random_range(-1.0..1.0);
            }
            h
        }

        /// Query `query` of image `b` predicts `object` exactly, with confident logits.
        fn put(&mut self, b: usize, query: usize, object: &Object) {
            let row = b * self.q + query;
            for (c, v) in self.logits[row * K..(row + 1) * K].iter_mut().enumerate() {
                *v = if c == object.label { 20.0 } else { -20.0 };
            }
            self.boxes[row * 4..(row + 1) * 4].copy_from_slice(&object.bx);
            if let Some(b3) = &mut self.boxes3d {
                b3[row * D3..(row + 1) * D3].copy_from_slice(&box3d::encode(object.raw3()));
            }
        }

        fn tensors(&self, device: &Device) -> HeadOutput {
            let b = self.logits.len() / (self.q * K);
            let t = |v: &[f32], d: usize| {
                Tensor::from_data(TensorData::new(v.to_vec(), [b, self.q, d]), device)
            };
            HeadOutput {
                logits: t(&self.logits, K),
                boxes: t(&self.boxes, 4),
                boxes3d: self.boxes3d.as_ref().map(|v| t(v, D3)),
            }
        }
    }

    #[derive(Clone, Copy)]
    struct Object {
        label: usize,
        bx: [f32; 4],
        ignore: bool,
    }

    impl Object {
        fn new(label: usize, bx: [f32; 4]) -> Self {
            Object {
                label,
                bx,
                ignore: false,
            }
        }

        fn ignored(self) -> Self {
            Object {
                ignore: true,
                ..self
            }
        }

        /// A raw 3D box derived from the 2D box (any plausible values).
        fn raw3(&self) -> [f32; BOX3_ENCODED] {
            let [cx, cy, w, _] = self.bx;
            let ry = 3.0 * cx - 1.0;
            [
                10.0 * cx - 5.0,
                4.0 * cy - 2.0,
                5.0 + 20.0 * w,
                4.0,
                1.8,
                1.5,
                ry.sin(),
                ry.cos(),
                1.0,
                0.0,
                -2.0,
            ]
        }
    }

    fn image(objects: &[Object]) -> ImageTargets {
        ImageTargets {
            labels: objects.iter().map(|o| o.label).collect(),
            boxes: objects.iter().map(|o| o.bx).collect(),
            boxes3d: objects.iter().map(|o| o.raw3()).collect(),
            ignore: objects.iter().map(|o| o.ignore).collect(),
        }
    }

    fn output(layers: &[Head], encoder: &Head, dn: Option<(&[Head], DnMeta)>) -> DinoOutput {
        output_on(layers, encoder, dn, &Device::flex())
    }

    fn output_on(
        layers: &[Head],
        encoder: &Head,
        dn: Option<(&[Head], DnMeta)>,
        device: &Device,
    ) -> DinoOutput {
        DinoOutput {
            layers: layers.iter().map(|h| h.tensors(device)).collect(),
            encoder: encoder.tensors(device),
            dn: dn.map(|(layers, meta)| DnOutput {
                layers: layers.iter().map(|h| h.tensors(device)).collect(),
                meta,
            }),
        }
    }

    fn criterion() -> Criterion {
        CriterionConfig::new().init()
    }

    const A: [f32; 4] = [0.3, 0.3, 0.2, 0.2];
    const B: [f32; 4] = [0.7, 0.6, 0.25, 0.3];
    const C: [f32; 4] = [0.5, 0.75, 0.1, 0.2];

    /// Predictions equal to the targets: no box loss at all and a vanishing class loss; any
    /// perturbation makes each term positive.
    #[test]
    fn perfect_predictions_cost_nothing() {
        let objects = [Object::new(0, A), Object::new(2, B)];
        let targets = [image(&objects)];
        let mut head = Head::background(1, 4, true);
        head.put(0, 3, &objects[0]);
        head.put(0, 1, &objects[1]);
        let mut enc = Head::background(1, 3, false);
        enc.put(0, 0, &objects[1]);
        enc.put(0, 2, &objects[0]);
        let v = criterion()
            .forward(&output(&[head.clone(), head.clone()], &enc, None), &targets)
            .values();
        for source in ["final", "aux0", "enc"] {
            let class = v.get(&format!("{source}/class")).unwrap();
            assert!((0.0..1e-6).contains(&class), "{source}: class {class}");
            assert_eq!(v.get(&format!("{source}/bbox")), Some(0.0), "{source}");
            assert_eq!(v.get(&format!("{source}/giou")), Some(0.0), "{source}");
        }
        assert_eq!(v.get("final/3d"), Some(0.0));
        assert_eq!(v.get("enc/3d"), None, "the encoder has no 3D head");
        assert!(v.total < 1e-5, "{}", v.total);

        // Perturb the last layer: a less confident class, a shifted box, a wrong depth.
        let mut worse = head.clone();
        worse.logits[3 * K] = 1.0;
        worse.boxes[4] += 0.02;
        worse.boxes3d.as_mut().unwrap()[3 * D3 + 2] += 0.1;
        let w = criterion()
            .forward(&output(&[head, worse], &enc, None), &targets)
            .values();
        assert!(w.get("final/class").unwrap() > 1e-3, "{w:?}");
        assert!(
            (w.get("final/bbox").unwrap() - 0.02 / 2.0).abs() < 1e-6,
            "{w:?}"
        );
        assert!(w.get("final/giou").unwrap() > 1e-3, "{w:?}");
        assert!(
            (w.get("final/3d").unwrap() - 0.1 / 2.0).abs() < 1e-6,
            "{w:?}"
        );
        assert_eq!(w.get("aux0/bbox"), Some(0.0));
    }

    /// The total is the weighted sum of the terms, and the config decides which sources add.
    #[test]
    fn total_is_the_weighted_sum_of_the_configured_terms() {
        let targets = [image(&[Object::new(1, A), Object::new(0, B).ignored()])];
        let layers = [Head::random(1, 5, true, 1), Head::random(1, 5, true, 2)];
        let enc = Head::random(1, 4, false, 3);
        let out = output(&layers, &enc, None);
        let cfg = CriterionConfig::new()
            .with_weight_class(1.5)
            .with_weight_3d(0.5);
        let crit = cfg.init();
        let v = crit.forward(&out, &targets).values();
        let names: Vec<&str> = v.terms.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "final/class",
                "final/bbox",
                "final/giou",
                "final/3d",
                "aux0/class",
                "aux0/bbox",
                "aux0/giou",
                "aux0/3d",
                "enc/class",
                "enc/bbox",
                "enc/giou"
            ]
        );
        let weight = |n: &str| match n.rsplit('/').next().unwrap() {
            "class" => 1.5,
            "bbox" => 5.0,
            "giou" => 2.0,
            _ => 0.5,
        };
        let sum: f32 = v.terms.iter().map(|(n, x)| weight(n) * x).sum();
        assert!((v.total - sum).abs() < 1e-4 * sum, "{} vs {sum}", v.total);
        let only_final = cfg
            .with_aux_loss(false)
            .with_encoder_loss(false)
            .init()
            .forward(&out, &targets)
            .values();
        assert_eq!(only_final.terms.len(), 4);
        assert_eq!(only_final.get("final/giou"), v.get("final/giou"));
    }

    /// Permuting the queries permutes the matching with them: the same losses.
    #[test]
    fn query_order_does_not_matter() {
        let targets = [
            image(&[
                Object::new(0, A),
                Object::new(2, B).ignored(),
                Object::new(1, C),
            ]),
            image(&[Object::new(1, B), Object::new(1, C)]),
        ];
        let q = 7;
        let head = Head::random(2, q, true, 11);
        let enc = Head::random(2, q, false, 12);
        let perm = [3, 6, 0, 5, 1, 4, 2];
        let permute = |h: &Head| {
            let mut p = h.clone();
            for b in 0..2 {
                for (to, &from) in perm.iter().enumerate() {
                    let (t, f) = (b * q + to, b * q + from);
                    p.logits[t * K..(t + 1) * K].copy_from_slice(&h.logits[f * K..(f + 1) * K]);
                    p.boxes[t * 4..(t + 1) * 4].copy_from_slice(&h.boxes[f * 4..(f + 1) * 4]);
                    if let (Some(pb), Some(hb)) = (&mut p.boxes3d, &h.boxes3d) {
                        pb[t * D3..(t + 1) * D3].copy_from_slice(&hb[f * D3..(f + 1) * D3]);
                    }
                }
            }
            p
        };
        // With the 3D cost in the matching too.
        for cost_3d in [0.0, 1.0] {
            let crit = CriterionConfig::new()
                .with_matcher(MatcherConfig::new().with_cost_3d(cost_3d))
                .init();
            let v = crit
                .forward(&output(std::slice::from_ref(&head), &enc, None), &targets)
                .values();
            let p = crit
                .forward(&output(&[permute(&head)], &permute(&enc), None), &targets)
                .values();
            assert!(v.total > 0.1);
            for ((name, a), (_, b)) in v.terms.iter().zip(&p.terms) {
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(1.0),
                    "{name}: {a} vs {b}"
                );
            }
        }
    }

    /// A query exactly on an ignored object costs what no query there costs; without the
    /// ignore flag the same query would be a (costly) false positive.
    #[test]
    fn ignored_objects_are_neither_rewarded_nor_punished() {
        let (kept, ignored) = (Object::new(0, A), Object::new(1, B).ignored());
        let enc = Head::background(1, 2, false);
        // Query 0 on the kept object, query 1 on the ignored one, query 2 background.
        let mut three = Head::random(1, 3, true, 5);
        three.put(0, 0, &kept);
        three.put(0, 1, &ignored);
        let with_ignored = criterion().forward(
            &output(&[three.clone()], &enc, None),
            &[image(&[kept, ignored])],
        );
        // No query on the ignored object: queries 0 and 2 only, and no ignored object.
        let two = Head {
            q: 2,
            logits: [&three.logits[..K], &three.logits[2 * K..]].concat(),
            boxes: [&three.boxes[..4], &three.boxes[8..]].concat(),
            boxes3d: three
                .boxes3d
                .as_ref()
                .map(|v| [&v[..D3], &v[2 * D3..]].concat()),
        };
        let without = criterion().forward(&output(&[two], &enc, None), &[image(&[kept])]);
        let (a, b) = (with_ignored.values(), without.values());
        assert_eq!(with_ignored.num_boxes, 1.0);
        for ((name, x), (_, y)) in a.terms.iter().zip(&b.terms) {
            assert!(
                (x - y).abs() <= 1e-6 * x.abs().max(1.0),
                "{name}: {x} vs {y}"
            );
        }
        // Not ignored, the object is matched and regressed; dropped, query 1 is a false
        // positive at logit 20.
        let seen = criterion()
            .forward(
                &output(&[three.clone()], &enc, None),
                &[image(&[kept, Object::new(1, B)])],
            )
            .values();
        assert_eq!(seen.get("final/bbox"), a.get("final/bbox"));
        let dropped = criterion()
            .forward(&output(&[three], &enc, None), &[image(&[kept])])
            .values();
        assert!(
            dropped.get("final/class").unwrap() > a.get("final/class").unwrap() + 1.0,
            "{dropped:?} vs {a:?}"
        );
    }

    /// `num_boxes` counts the non-ignored objects of the whole batch (at least 1).
    #[test]
    fn num_boxes_counts_non_ignored_objects() {
        let enc = Head::background(2, 3, false);
        let head = Head::random(2, 4, true, 9);
        let out = output(&[head], &enc, None);
        let num = |t: &[ImageTargets]| criterion().forward(&out, t).num_boxes;
        let (a, b, c) = (Object::new(0, A), Object::new(1, B), Object::new(2, C));
        assert_eq!(num(&[image(&[a]), image(&[b, c])]), 3.0);
        assert_eq!(num(&[image(&[a, c.ignored()]), image(&[b, c])]), 3.0);
        assert_eq!(num(&[image(&[a.ignored()]), image(&[])]), 1.0);
        assert_eq!(num(&[image(&[]), image(&[])]), 1.0);
    }

    /// Two images with two denoising groups of `max_gt = 2`: image 0 has two objects, image 1
    /// one (after an ignored one, which denoising skips), so half its slots are padding.
    fn dn_case() -> ([ImageTargets; 2], Vec<Object>, DnMeta) {
        let objects = vec![Object::new(0, A), Object::new(2, B), Object::new(1, C)];
        let targets = [
            image(&objects[..2]),
            image(&[Object::new(0, [0.2, 0.8, 0.1, 0.1]).ignored(), objects[2]]),
        ];
        let meta = DnMeta {
            groups: 2,
            max_gt: 2,
            num_gt: vec![2, 1],
        };
        (targets, objects, meta)
    }

    /// Positives on their objects, negatives at low scores (boxes anywhere), padding random.
    fn dn_head(objects: &[Object], meta: &DnMeta, seed: u64) -> Head {
        let n = meta.num_queries();
        let mut h = Head::random(2, n, true, seed);
        for g in 0..meta.groups {
            let start = g * meta.group_size();
            h.put(0, start, &objects[0]);
            h.put(0, start + 1, &objects[1]);
            h.put(1, start, &objects[2]);
            for (b, negatives) in [(0, 0..2), (1, 0..1)] {
                for slot in negatives {
                    let row = b * n + start + meta.max_gt + slot;
                    h.logits[row * K..(row + 1) * K].fill(-20.0);
                }
            }
        }
        h
    }

    #[test]
    fn denoising_loss_vanishes_on_the_targets_and_ignores_padding() {
        let (targets, objects, meta) = dn_case();
        let main = [Head::random(2, 5, true, 1), Head::random(2, 5, true, 2)];
        let enc = Head::random(2, 5, false, 3);
        let dn = dn_head(&objects, &meta, 4);
        let run = |dn: &Head| {
            let layers = [dn.clone(), dn.clone()];
            criterion()
                .forward(
                    &output(&main, &enc, Some((&layers, meta.clone()))),
                    &targets,
                )
                .values()
        };
        let v = run(&dn);
        for source in ["dn", "dn_aux0"] {
            let class = v.get(&format!("{source}/class")).unwrap();
            assert!((0.0..1e-6).contains(&class), "{source}: {class}");
            for kind in ["bbox", "giou", "3d"] {
                assert_eq!(
                    v.get(&format!("{source}/{kind}")),
                    Some(0.0),
                    "{source}/{kind}"
                );
            }
        }

        // Padding (image 1, slot 1 of both halves of each group) takes no loss.
        let n = meta.num_queries();
        let mut padded = dn_head(&objects, &meta, 99);
        for g in 0..meta.groups {
            for slot in [1, meta.max_gt + 1] {
                let row = n + g * meta.group_size() + slot;
                padded.logits[row * K..(row + 1) * K].fill(7.0);
                padded.boxes[row * 4] = 0.123;
            }
        }
        assert_eq!(run(&padded), v);

        // A confident negative is punished; a shifted positive box costs its L1 over
        // num_boxes · groups = 3 · 2.
        let mut bad = dn.clone();
        let negative = meta.max_gt;
        bad.logits[negative * K] = 5.0;
        for g in 0..meta.groups {
            bad.boxes[(g * meta.group_size()) * 4] += 0.03;
        }
        let w = run(&bad);
        assert!(w.get("dn/class").unwrap() > 0.1, "{w:?}");
        assert!(
            (w.get("dn/bbox").unwrap() - 0.06 / 6.0).abs() < 1e-6,
            "{w:?}"
        );
        // The matching queries' terms don't see the denoising queries.
        assert_eq!(w.get("final/class"), v.get("final/class"));
        // Denoising off: no dn terms.
        let off = CriterionConfig::new().with_dn_loss(false).init();
        let layers = [dn.clone()];
        let o = off
            .forward(
                &output(&main, &enc, Some((&layers, meta.clone()))),
                &targets,
            )
            .values();
        assert!(o.terms.iter().all(|(name, _)| !name.starts_with("dn")));
    }

    /// Two images, 6 queries: two near each object, the rest elsewhere; moderate logits.
    fn gradient_case() -> ([ImageTargets; 2], Vec<Head>, Head, Vec<Head>, DnMeta) {
        let (targets, objects, meta) = dn_case();
        let mut layers = Vec::new();
        for seed in 0..2 {
            let mut h = Head::random(2, 6, true, 20 + seed);
            let near =
                |o: &Object, d: f32| [o.bx[0] + d, o.bx[1] - d, o.bx[2] + d, o.bx[3] + 0.5 * d];
            for (b, q, o) in [(0, 4, 0), (0, 1, 1), (1, 2, 2)] {
                let row = b * 6 + q;
                h.boxes[row * 4..(row + 1) * 4].copy_from_slice(&near(&objects[o], 0.03));
                h.logits[row * K + objects[o].label] = 0.0;
            }
            // A free query (image 0, query 5) fairly confident of a class absent there.
            h.logits[5 * K + 1] = 1.0;
            for (b, q, o) in [(0, 1, 1), (1, 2, 2)] {
                h.logits[(b * 6 + q) * K + objects[o].label] = 1.5;
            }
            layers.push(h);
        }
        let enc = Head::random(2, 6, false, 30);
        let mut dn = Vec::new();
        for seed in 0..2 {
            let mut h = Head::random(2, meta.num_queries(), true, 40 + seed);
            let clean = dn_head(&objects, &meta, 0);
            // Positive boxes a little off their objects, so that the L1 is differentiable.
            for (v, c) in h.boxes.iter_mut().zip(&clean.boxes) {
                *v = 0.8 * *v + 0.2 * c;
            }
            dn.push(h);
        }
        (targets, layers, enc, dn, meta)
    }

    fn leaf(h: &Head, device: &Device) -> HeadOutput {
        let out = h.tensors(device);
        HeadOutput {
            logits: out.logits.require_grad(),
            boxes: out.boxes.require_grad(),
            boxes3d: out.boxes3d.map(Tensor::require_grad),
        }
    }

    #[test]
    fn gradients_reach_every_input_and_match_finite_differences() {
        let (targets, layers, enc, dn, meta) = gradient_case();
        let crit = CriterionConfig::new()
            .with_matcher(MatcherConfig::new().with_cost_3d(1.0))
            .init();
        let device = Device::flex().autodiff();
        let leaves: Vec<HeadOutput> = layers.iter().map(|h| leaf(h, &device)).collect();
        let enc_leaf = leaf(&enc, &device);
        let dn_leaves: Vec<HeadOutput> = dn.iter().map(|h| leaf(h, &device)).collect();
        let out = DinoOutput {
            layers: leaves.clone(),
            encoder: enc_leaf.clone(),
            dn: Some(DnOutput {
                layers: dn_leaves.clone(),
                meta: meta.clone(),
            }),
        };
        let losses = crit.forward(&out, &targets);
        let grads = losses.total.backward();
        let grad = |t: &Tensor<3>, what: &str| -> Vec<f32> {
            let g = host(
                t.grad(&grads)
                    .unwrap_or_else(|| panic!("{what}: no gradient")),
            );
            assert!(g.iter().all(|x| x.is_finite()), "{what}: not finite");
            assert!(g.iter().any(|x| *x != 0.0), "{what}: all zero");
            g
        };
        let mut final_grads = None;
        for (name, h) in [
            ("final", &leaves[1]),
            ("aux", &leaves[0]),
            ("enc", &enc_leaf),
        ]
        .into_iter()
        .chain([("dn", &dn_leaves[1]), ("dn_aux", &dn_leaves[0])])
        {
            let g = (
                grad(&h.logits, &format!("{name} logits")),
                grad(&h.boxes, &format!("{name} boxes")),
                h.boxes3d
                    .as_ref()
                    .map(|t| grad(t, &format!("{name} boxes3d"))),
            );
            if name == "final" {
                final_grads = Some(g);
            }
        }
        let (g_logits, g_boxes, g_3d) = final_grads.unwrap();
        let g_3d = g_3d.unwrap();
        let dn_box_grad = host(dn_leaves[1].boxes.grad(&grads).unwrap());

        // Central differences of the total on the plain device.
        let total = |layers: &[Head], dn: &[Head]| -> f64 {
            let out = output(layers, &enc, Some((dn, meta.clone())));
            f64::from(crit.forward(&out, &targets).values().total)
        };
        let check = |what: &str, analytic: f32, plus: f64, minus: f64, h: f32| {
            let fd = ((plus - minus) / (2.0 * f64::from(h))) as f32;
            // Rounding of the f32 total (~1e-5) over 2h, plus 2 % of the value.
            let tol = 2e-5 / h + 2e-2 * analytic.abs();
            assert!(
                (fd - analytic).abs() <= tol,
                "{what}: finite difference {fd} vs autodiff {analytic}"
            );
        };
        let (row_matched, row_free) = (4, 5); // image 0: query 4 is on object 0, 5 is free.
        for (what, index, h) in [
            ("logit of a matched query, its class", row_matched * K, 1e-2),
            (
                "logit of a matched query, other class",
                row_matched * K + 1,
                1e-2,
            ),
            ("logit of an unmatched query", row_free * K + 1, 1e-2),
        ] {
            let shifted = |d: f32| {
                let mut l = layers.clone();
                l[1].logits[index] += d;
                total(&l, &dn)
            };
            check(what, g_logits[index], shifted(h), shifted(-h), h);
        }
        for (what, index) in [("cx", row_matched * 4), ("h", row_matched * 4 + 3)] {
            let h = 2e-3;
            let shifted = |d: f32| {
                let mut l = layers.clone();
                l[1].boxes[index] += d;
                total(&l, &dn)
            };
            check(what, g_boxes[index], shifted(h), shifted(-h), h);
        }
        // 3D: a random prediction is far (more than h) from its encoded target.
        let index = row_matched * D3 + 2;
        let h = 2e-3;
        let shifted = |d: f32| {
            let mut l = layers.clone();
            l[1].boxes3d.as_mut().unwrap()[index] += d;
            total(&l, &dn)
        };
        check("ln z", g_3d[index], shifted(h), shifted(-h), h);
        // A denoising positive's box.
        let index = 1;
        let shifted = |d: f32| {
            let mut l = dn.clone();
            l[1].boxes[index] += d;
            total(&layers, &l)
        };
        check(
            "dn positive cy",
            dn_box_grad[index],
            shifted(h),
            shifted(-h),
            h,
        );
    }
}
