//! On random frames, the metrics at a threshold (from one matching per frame over all
//! detections) equal an independent brute force that re-matches only the detections at or
//! above the threshold; and AP equals the envelope area built from those brute-force counts.

use proptest::prelude::*;
use stalefusion_eval::{Evaluator, GroundTruth, MatchCriterion};
use stalefusion_geom::nalgebra::{Point3, Vector3};
use stalefusion_geom::{Box2, Box3, Class, Detection};

fn box3(x: f64, z: f64) -> Box3 {
    Box3::in_camera(
        Point3::new(x, 1.0, z),
        Vector3::new(4.0, 1.8, 1.5),
        0.0,
        Vector3::zeros(),
    )
}

/// A 2D box whose position follows the ground position, so the IoU criterion also matches
/// nearby objects.
fn box2(x: f64, z: f64) -> Box2 {
    let (u, v) = (40.0 * x, 40.0 * z);
    Box2::new(u, v, u + 60.0, v + 60.0)
}

/// Small position grid and few distinct scores, so ties and near-misses are common.
fn object() -> impl Strategy<Value = (usize, f64, f64)> {
    (0..3usize, -6i32..6, -6i32..6).prop_map(|(c, x, z)| (c, x as f64 * 0.5, 20.0 + z as f64 * 0.5))
}

fn frame() -> impl Strategy<Value = (Vec<Detection>, Vec<GroundTruth>)> {
    let dets = prop::collection::vec((object(), 0u8..8), 0..8).prop_map(|v| {
        v.into_iter()
            .map(|((c, x, z), s)| Detection {
                class: Class::ALL[c],
                score: f32::from(s) / 8.0,
                box2: box2(x, z),
                box3: box3(x, z),
            })
            .collect::<Vec<_>>()
    });
    let gts = prop::collection::vec((object(), prop::bool::weighted(0.25)), 0..6).prop_map(|v| {
        v.into_iter()
            .map(|((c, x, z), ignore)| GroundTruth {
                class: Class::ALL[c],
                box2: box2(x, z),
                box3: box3(x, z),
                ignore,
            })
            .collect::<Vec<_>>()
    });
    (dets, gts)
}

/// Independent greedy matcher: only the detections with `score >= t`, one class at a time,
/// by selection of the highest remaining score each step. Returns (tp, fp, n_gt) per class.
fn brute_force(
    c: &MatchCriterion,
    frames: &[(Vec<Detection>, Vec<GroundTruth>)],
    t: f32,
) -> [(usize, usize, usize); 3] {
    let mut out = [(0, 0, 0); 3];
    for (dets, gts) in frames {
        for class in Class::ALL {
            let k = class.index();
            let mut pending: Vec<usize> = (0..dets.len())
                .filter(|&i| dets[i].class == class && dets[i].score >= t)
                .collect();
            let mut taken = vec![false; gts.len()];
            while !pending.is_empty() {
                // Highest score; ties: lowest index (pending is ascending).
                let mut pos = 0;
                for (p, &i) in pending.iter().enumerate() {
                    if dets[i].score > dets[pending[pos]].score {
                        pos = p;
                    }
                }
                let d = &dets[pending.remove(pos)];
                let fits = |j: usize| -> Option<f64> {
                    let g = &gts[j];
                    if g.class != class || taken[j] {
                        return None;
                    }
                    match *c {
                        MatchCriterion::BevCenter { car, cyc, ped } => {
                            let r = [car, cyc, ped][k];
                            let dist = ((d.box3.center.x - g.box3.center.x).powi(2)
                                + (d.box3.center.z - g.box3.center.z).powi(2))
                            .sqrt();
                            (dist <= r).then_some(-dist)
                        }
                        MatchCriterion::Iou2d { threshold } => {
                            let iou = d.box2.iou(&g.box2);
                            (iou >= threshold).then_some(iou)
                        }
                    }
                };
                let pick = |ignored: bool| {
                    (0..gts.len())
                        .filter(|&j| gts[j].ignore == ignored)
                        .filter_map(|j| fits(j).map(|q| (q, j)))
                        .fold(None, |best: Option<(f64, usize)>, (q, j)| match best {
                            Some((bq, _)) if bq >= q => best,
                            _ => Some((q, j)),
                        })
                };
                if let Some((_, j)) = pick(false) {
                    taken[j] = true;
                    out[k].0 += 1;
                } else if let Some((_, j)) = pick(true) {
                    taken[j] = true;
                } else {
                    out[k].1 += 1;
                }
            }
            out[k].2 += gts.iter().filter(|g| g.class == class && !g.ignore).count();
        }
    }
    out
}

fn check(c: MatchCriterion, frames: &[(Vec<Detection>, Vec<GroundTruth>)]) {
    let mut e = Evaluator::new(c).unwrap();
    for (d, g) in frames {
        e.add_frame(d, g);
    }
    // Every score that occurs (exact ties at the threshold), between them, and the extremes.
    let mut thresholds: Vec<f32> = (0..=17).map(|s| s as f32 / 16.0).collect();
    thresholds.extend([-1.0, 2.0]);
    for &t in &thresholds {
        let r = e.finish(t);
        let brute = brute_force(&c, frames, t);
        for class in Class::ALL {
            let m = r.class(class);
            let (tp, fp, n_gt) = brute[class.index()];
            assert_eq!(
                (m.tp, m.fp, m.r#fn, m.n_gt),
                (tp, fp, n_gt - tp, n_gt),
                "{class} at threshold {t} ({})",
                c.name()
            );
        }
    }
    // AP from brute-force counts at each distinct score, descending.
    let mut scores: Vec<f32> = frames
        .iter()
        .flat_map(|(d, _)| d.iter().map(|d| d.score))
        .collect();
    scores.sort_by(|a, b| b.total_cmp(a));
    scores.dedup();
    let r = e.finish(0.5);
    for class in Class::ALL {
        let k = class.index();
        let pr: Vec<(f64, f64)> = scores
            .iter()
            .map(|&s| {
                let (tp, fp, n_gt) = brute_force(&c, frames, s)[k];
                let p = if tp + fp == 0 {
                    0.0
                } else {
                    tp as f64 / (tp + fp) as f64
                };
                let rc = if n_gt == 0 {
                    0.0
                } else {
                    tp as f64 / n_gt as f64
                };
                (p, rc)
            })
            .collect();
        let mut ap = 0.0;
        let mut prev_recall = 0.0;
        for i in 0..pr.len() {
            let envelope = pr[i..].iter().map(|x| x.0).fold(0.0, f64::max);
            ap += (pr[i].1 - prev_recall) * envelope;
            prev_recall = pr[i].1;
        }
        let got = r.class(class).ap;
        assert!((got - ap).abs() < 1e-12, "{class} AP {got} vs {ap}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn threshold_is_a_prefix_bev(frames in prop::collection::vec(frame(), 1..5)) {
        check(MatchCriterion::bev_center(), &frames);
    }

    #[test]
    fn threshold_is_a_prefix_iou(frames in prop::collection::vec(frame(), 1..5)) {
        check(MatchCriterion::Iou2d { threshold: 0.3 }, &frames);
    }
}
