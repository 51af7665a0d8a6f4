//! Post-processing of DINO (`PostProcess`): per image the `top_k` highest sigmoid scores over
//! all queries × classes (one query may yield detections of several classes), no NMS; then
//! [`to_detection`] turns one into a [`Detection`] in pixels and the camera frame.

use burn::config::Config;
use stalefusion_geom::nalgebra::{Point3, Vector3};
use stalefusion_geom::{Box2, Box3, Class, Detection};

use crate::box3d;
use crate::host;
use crate::output::{BOX3_ENCODED, HeadOutput};

/// How many detections to keep.
#[derive(Config, Debug, PartialEq)]
pub struct PostprocessConfig {
    /// Detections kept per image: the highest scores over all queries × classes.
    #[config(default = 100)]
    pub top_k: usize,
    /// Smallest score kept (applied after the top-K), for classes without an entry in
    /// `class_score_thresholds`; evaluation sets it to 0 to keep the whole top-K.
    #[config(default = 0.3)]
    pub score_threshold: f32,
    /// Smallest score kept per class index (the order of [`Class::ALL`]), e.g. chosen for the
    /// best F1 on a calibration split; empty (or shorter than the classes): `score_threshold`.
    #[config(default = "Vec::new()")]
    pub class_score_thresholds: Vec<f32>,
    /// Circle NMS in the bird's-eye view per class index (CenterPoint's): a detection whose
    /// 3D centre lies within this many metres (camera `x`, `z`) of a higher-scored kept one
    /// of its class is dropped. Empty, shorter than the classes, or 0: no suppression. The
    /// one-to-one matching of training should leave no duplicates, but a model trained
    /// briefly keeps many. The default (Car 2 m, Cyc and Ped 1.5 m, in [`Class::ALL`] order)
    /// was chosen on the benchmark's calibration logs (docs/results.md, "Change 3").
    #[config(default = "vec![2.0, 1.5, 1.5]")]
    pub nms_radius_m: Vec<f32>,
}

impl PostprocessConfig {
    /// The smallest score kept for class index `k`.
    pub fn threshold(&self, k: usize) -> f32 {
        self.class_score_thresholds
            .get(k)
            .copied()
            .unwrap_or(self.score_threshold)
    }
}

/// One detection before conversion to pixels and [`Box3`].
#[derive(Debug, Clone, PartialEq)]
pub struct RawDetection {
    /// The query it comes from.
    pub query: usize,
    /// Its class index (the order of [`Class::ALL`]).
    pub class_index: usize,
    /// `σ(logit)` of that query and class.
    pub score: f32,
    /// The query's 2D box `(cx, cy, w, h)`, normalized by the image size.
    pub box2: [f32; 4],
    /// The query's decoded raw 3D box `[x, y, z, l, w, h, sin ry, cos ry, vx, vy, vz]` (camera
    /// frame, see [`box3d::decode`]); `None` for outputs without a 3D head (the encoder).
    pub box3: Option<[f32; BOX3_ENCODED]>,
}

/// The detections of every image of `out`, highest score first (ties: lower query, then lower
/// class first). NaN scores are dropped.
pub fn postprocess(out: &HeadOutput, cfg: &PostprocessConfig) -> Vec<Vec<RawDetection>> {
    let [b, q, k] = out.logits.dims();
    let logits = host(out.logits.clone());
    let boxes = host(out.boxes.clone());
    let boxes3d = out.boxes3d.as_ref().map(|t| host(t.clone()));
    (0..b)
        .map(|bi| {
            let scores: Vec<f32> = logits[bi * q * k..(bi + 1) * q * k]
                .iter()
                .map(|&x| 1.0 / (1.0 + (-x).exp()))
                .collect();
            let mut order: Vec<usize> = (0..q * k).filter(|&i| !scores[i].is_nan()).collect();
            let by_score = |a: &usize, b: &usize| scores[*b].total_cmp(&scores[*a]).then(a.cmp(b));
            if order.len() > cfg.top_k {
                if cfg.top_k > 0 {
                    order.select_nth_unstable_by(cfg.top_k - 1, by_score);
                }
                order.truncate(cfg.top_k);
            }
            order.sort_unstable_by(by_score);
            let dets = order
                .into_iter()
                .filter(|&i| scores[i] >= cfg.threshold(i % k))
                .map(|i| {
                    let (query, class_index) = (i / k, i % k);
                    let row = bi * q + query;
                    let b2 = &boxes[row * 4..row * 4 + 4];
                    RawDetection {
                        query,
                        class_index,
                        score: scores[i],
                        box2: [b2[0], b2[1], b2[2], b2[3]],
                        box3: boxes3d.as_ref().map(|v| {
                            let d = BOX3_ENCODED;
                            let enc: [f32; BOX3_ENCODED] =
                                v[row * d..(row + 1) * d].try_into().expect("11 values");
                            box3d::decode(enc)
                        }),
                    }
                });
            circle_nms(dets, &cfg.nms_radius_m)
        })
        .collect()
}

/// Greedy circle NMS over `dets` in score order (see [`PostprocessConfig::nms_radius_m`]).
/// Detections without a 3D box are kept. Applied before or after a score threshold, it keeps
/// the same detections above it: a detection is dropped only by higher-scored ones.
fn circle_nms(dets: impl Iterator<Item = RawDetection>, radius_m: &[f32]) -> Vec<RawDetection> {
    let mut kept: Vec<RawDetection> = Vec::new();
    for d in dets {
        let r = radius_m.get(d.class_index).copied().unwrap_or(0.0);
        let near = |other: &RawDetection| match (d.box3, other.box3) {
            (Some(a), Some(b)) => (a[0] - b[0]).hypot(a[2] - b[2]) < r,
            _ => false,
        };
        if r > 0.0
            && kept
                .iter()
                .any(|k| k.class_index == d.class_index && near(k))
        {
            continue;
        }
        kept.push(d);
    }
    kept
}

/// A [`RawDetection`] as a [`Detection`]: the 2D box in pixels of an image `(width, height)`,
/// the 3D box via [`Box3::in_camera`] with `rotation_y = atan2(sin ry, cos ry)`. `None` when
/// it has no 3D box or its class index is not a [`Class`].
pub fn to_detection(d: &RawDetection, image_size: (usize, usize)) -> Option<Detection> {
    let class = *Class::ALL.get(d.class_index)?;
    let b3 = d.box3?;
    let (w, h) = (image_size.0 as f64, image_size.1 as f64);
    let [cx, cy, bw, bh] = d.box2.map(f64::from);
    let box2 = Box2::new(
        (cx - 0.5 * bw) * w,
        (cy - 0.5 * bh) * h,
        (cx + 0.5 * bw) * w,
        (cy + 0.5 * bh) * h,
    );
    let v = b3.map(f64::from);
    let box3 = Box3::in_camera(
        Point3::new(v[0], v[1], v[2]),
        Vector3::new(v[3], v[4], v[5]),
        v[6].atan2(v[7]),
        Vector3::new(v[8], v[9], v[10]),
    );
    Some(Detection {
        class,
        score: d.score,
        box2,
        box3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Tensor, TensorData};

    fn t3(v: Vec<f32>, shape: [usize; 3]) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v, shape), &Device::flex())
    }

    use crate::matcher::sigmoid;

    /// The default config without NMS: the cases below place boxes of one class close.
    fn plain() -> PostprocessConfig {
        PostprocessConfig::new().with_nms_radius_m(Vec::new())
    }

    /// Two images, three queries, two classes.
    fn output(with_3d: bool) -> (HeadOutput, Vec<[f32; BOX3_ENCODED]>) {
        #[rustfmt::skip]
        let logits = vec![
            // image 0: (q0: 1.0, -2.0), (q1: 3.0, 2.0), (q2: -1.0, 0.5)
            1.0, -2.0, 3.0, 2.0, -1.0, 0.5,
            // image 1
            0.0, 0.0, -5.0, 4.0, 0.0, -3.0,
        ];
        let boxes: Vec<f32> = (0..6)
            .flat_map(|i| [0.1 + 0.1 * i as f32, 0.5, 0.2, 0.4])
            .collect();
        let raws: Vec<[f32; BOX3_ENCODED]> = (0..6)
            .map(|i| {
                let ry = -2.5 + i as f32;
                let i = i as f32;
                [
                    i - 2.0,
                    1.2,
                    8.0 + i,
                    4.0,
                    1.8,
                    1.5,
                    ry.sin(),
                    ry.cos(),
                    i,
                    0.0,
                    -1.0,
                ]
            })
            .collect();
        let enc: Vec<f32> = raws.iter().flat_map(|r| box3d::encode(*r)).collect();
        let out = HeadOutput {
            logits: t3(logits, [2, 3, 2]),
            boxes: t3(boxes, [2, 3, 4]),
            boxes3d: with_3d.then(|| t3(enc, [2, 3, BOX3_ENCODED])),
        };
        (out, raws)
    }

    #[test]
    fn top_k_over_queries_and_classes() {
        let (out, raws) = output(true);
        let dets = postprocess(&out, &plain().with_top_k(4));
        assert_eq!(dets.len(), 2);
        let got: Vec<(usize, usize)> = dets[0].iter().map(|d| (d.query, d.class_index)).collect();
        // Logits 3.0 (q1 c0), 2.0 (q1 c1), 1.0 (q0 c0), 0.5 (q2 c1): one query, two classes.
        assert_eq!(got, vec![(1, 0), (1, 1), (0, 0), (2, 1)]);
        assert!((dets[0][0].score - sigmoid(3.0)).abs() < 1e-6);
        assert!(dets[0].windows(2).all(|w| w[0].score >= w[1].score));
        // Ties (three logits 0.0 in image 1) break by query, then class.
        let got: Vec<(usize, usize)> = dets[1].iter().map(|d| (d.query, d.class_index)).collect();
        assert_eq!(got, vec![(1, 1), (0, 0), (0, 1), (2, 0)]);
        // Boxes and 3D come from the detection's query.
        let d = &dets[1][0];
        assert!((d.box2[0] - 0.5).abs() < 1e-6, "{:?}", d.box2);
        let b3 = d.box3.unwrap();
        for (g, w) in b3.iter().zip(&raws[4]) {
            assert!((g - w).abs() < 1e-4, "{b3:?} vs {:?}", raws[4]);
        }
        // The threshold keeps scores of at least σ(1.5): 3.0 and 2.0 only.
        let cfg = plain().with_score_threshold(sigmoid(1.5));
        let dets = postprocess(&out, &cfg);
        assert_eq!(dets[0].len(), 2);
        assert_eq!(dets[1].len(), 1);
        // Per class: class 0 at σ(2.5) keeps only 3.0; class 1 falls back to σ(1.5).
        let cfg = cfg.with_class_score_thresholds(vec![sigmoid(2.5)]);
        let got: Vec<(usize, usize)> = postprocess(&out, &cfg)[0]
            .iter()
            .map(|d| (d.query, d.class_index))
            .collect();
        assert_eq!(got, vec![(1, 0), (1, 1)]);
        let cfg = cfg.with_class_score_thresholds(vec![sigmoid(2.5), sigmoid(2.5)]);
        assert_eq!(postprocess(&out, &cfg)[0].len(), 1);
        // All of them when top_k exceeds Q·K; none with top_k 0.
        let all = plain().with_score_threshold(0.0);
        assert_eq!(postprocess(&out, &all)[0].len(), 6);
        let none = postprocess(&out, &plain().with_top_k(0));
        assert!(none.iter().all(Vec::is_empty));
    }

    #[test]
    fn to_detection_in_pixels_and_camera_frame() {
        let ry = 2.9f64;
        let raw = [
            1.0,
            2.0,
            10.0,
            4.0,
            2.0,
            1.5,
            ry.sin(),
            ry.cos(),
            1.0,
            0.0,
            2.0,
        ]
        .map(|v: f64| v as f32);
        let d = RawDetection {
            query: 0,
            class_index: 2,
            score: 0.8,
            box2: [0.5, 0.5, 0.2, 0.4],
            box3: Some(box3d::decode(box3d::encode(raw))),
        };
        let det = to_detection(&d, (200, 100)).unwrap();
        assert_eq!(det.class, Class::Ped);
        assert_eq!(det.score, 0.8);
        let b = det.box2;
        for (g, w) in [b.x1, b.y1, b.x2, b.y2]
            .iter()
            .zip([80.0, 30.0, 120.0, 70.0])
        {
            assert!((g - w).abs() < 1e-4, "{b:?}");
        }
        let want = Box3::in_camera(
            Point3::new(1.0, 2.0, 10.0),
            Vector3::new(4.0, 2.0, 1.5),
            ry,
            Vector3::new(1.0, 0.0, 2.0),
        );
        assert!((det.box3.center - want.center).norm() < 1e-4);
        assert!((det.box3.size - want.size).norm() < 1e-4);
        assert!((det.box3.velocity - want.velocity).norm() < 1e-4);
        assert!(det.box3.rotation.angle_to(&want.rotation) < 1e-5);
        assert!((det.box3.rotation_y() - ry).abs() < 1e-5);
        // No 3D box or an unknown class: no detection.
        assert!(
            to_detection(
                &RawDetection {
                    box3: None,
                    ..d.clone()
                },
                (200, 100)
            )
            .is_none()
        );
        assert!(
            to_detection(
                &RawDetection {
                    class_index: 3,
                    ..d
                },
                (200, 100)
            )
            .is_none()
        );
    }

    #[test]
    fn encoder_outputs_have_no_3d() {
        let (out, _) = output(false);
        let dets = postprocess(&out, &plain().with_top_k(2));
        assert!(dets.iter().flatten().all(|d| d.box3.is_none()));
    }

    #[test]
    fn circle_nms_drops_lower_scored_neighbours_of_the_same_class() {
        let det = |query, class_index, score, x: f32, z: f32| RawDetection {
            query,
            class_index,
            score,
            box2: [0.5, 0.5, 0.1, 0.1],
            box3: Some([x, 1.0, z, 4.0, 1.8, 1.5, 0.0, 1.0, 0.0, 0.0, 0.0]),
        };
        let dets = vec![
            det(0, 0, 0.9, 0.0, 20.0),
            // 1.5 m from the first (hypot of 0.9 and 1.2): dropped by a 2 m car radius.
            det(1, 0, 0.8, 0.9, 21.2),
            // Same place, another class: kept.
            det(2, 1, 0.7, 0.0, 20.0),
            // 2.5 m away: kept.
            det(3, 0, 0.6, 0.0, 22.5),
            // Within 1 m of the cyclist, but class 2 has no radius: kept.
            det(4, 2, 0.5, 0.1, 20.0),
            // Within the cyclist's 0.5 m: dropped.
            det(5, 1, 0.4, 0.3, 20.2),
        ];
        let queries = |radius: &[f32]| -> Vec<usize> {
            circle_nms(dets.clone().into_iter(), radius)
                .iter()
                .map(|d| d.query)
                .collect()
        };
        assert_eq!(queries(&[2.0, 0.5]), vec![0, 2, 3, 4]);
        assert_eq!(queries(&[]), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(queries(&[0.0, 0.0, 0.0]), vec![0, 1, 2, 3, 4, 5]);
    }
}
