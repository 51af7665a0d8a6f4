//! The criterion's tests: hand-built predictions with known losses, the ignore and
//! denoising rules, and gradients against finite differences.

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
        let near = |o: &Object, d: f32| [o.bx[0] + d, o.bx[1] - d, o.bx[2] + d, o.bx[3] + 0.5 * d];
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
