//! The Burn batcher on samples of a synthetic log: shapes, dense pillars equal to the sparse
//! ones cell by cell, target padding and normalization, errors for samples that do not stack.

mod common;

use burn::prelude::*;
use common::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{
    BOX3_VALUES, DataError, Dataset, IgnoreRule, Sample, SampleBatch, SampleBatcher, SampleConfig,
    SampleKey, to_tensors,
};

fn samples() -> (tempfile::TempDir, Vec<Sample>) {
    let spec = Spec {
        sweeps: 4,
        ..Spec::default()
    };
    let (dir, path) = log(&spec);
    let cfg = SampleConfig {
        ignore: IgnoreRule {
            min_box_px: 1.0,
            ..Default::default()
        },
        ..SampleConfig::default()
    };
    let ds = Dataset::open(&[&path], cfg).expect("dataset");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut out: Vec<Sample> = [(2, 0), (2, 1), (3, 0)]
        .into_iter()
        .map(|(sweep, camera)| {
            ds.sample(
                SampleKey {
                    log: 0,
                    sweep,
                    camera,
                },
                &mut rng,
            )
            .expect("sample")
        })
        .collect();
    // The front camera sees the agents; make the second sample hold fewer targets than the
    // first, and the third none, so that both need padding.
    assert!(
        out[0].targets.len() >= 2,
        "front camera targets: {}",
        out[0].targets.len()
    );
    out[1].targets = out[0].targets[..1].to_vec();
    out[2].targets.clear();
    (dir, out)
}

fn floats<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data().try_to_vec::<f32>().expect("f32 data")
}

fn bools<const D: usize>(t: &Tensor<D, Bool>) -> Vec<bool> {
    t.to_data().try_to_vec::<bool>().expect("bool data")
}

fn ints<const D: usize>(t: &Tensor<D, Int>) -> Vec<i64> {
    t.to_data().iter::<i64>().collect()
}

fn check_pillars(
    name: &str,
    samples: &[Sample],
    get: impl Fn(&Sample) -> (&stalefusion_data::Pillars, usize),
    points: &Tensor<4>,
    mask: &Tensor<3>,
) {
    let [b, p, n, d] = points.dims();
    assert_eq!(mask.dims(), [b, p, n], "{name} mask shape");
    let (pf, pm) = (floats(points), floats(mask));
    let mut total = 0usize;
    for (bi, s) in samples.iter().enumerate() {
        let (pil, num_points) = get(s);
        assert_eq!(
            (pil.grid_h * pil.grid_w, pil.max_points, pil.num_features),
            (p, n, d)
        );
        let mut expect_mask = vec![0.0f32; p * n];
        let mut expect_feat = vec![0.0f32; p * n * d];
        for pi in 0..pil.len() {
            let (row, col) = pil.cell_of(pi);
            let cell = row * pil.grid_w + col;
            for slot in 0..n {
                let at = cell * n + slot;
                expect_mask[at] = f32::from(pil.mask[pi * n + slot]);
                expect_feat[at * d..(at + 1) * d].copy_from_slice(pil.slot(pi, slot));
            }
        }
        let got_mask = &pm[bi * p * n..(bi + 1) * p * n];
        let got_feat = &pf[bi * p * n * d..(bi + 1) * p * n * d];
        assert_eq!(got_mask, &expect_mask[..], "{name} mask of sample {bi}");
        assert_eq!(got_feat, &expect_feat[..], "{name} features of sample {bi}");
        let count = got_mask.iter().filter(|&&m| m == 1.0).count();
        assert!(got_mask.iter().all(|&m| m == 0.0 || m == 1.0));
        assert_eq!(
            count,
            num_points - pil.dropped,
            "{name} mask count = points kept"
        );
        total += count;
    }
    assert!(total > 0, "{name}: the samples hold points");
}

#[test]
fn batch_shapes_pillars_and_padded_targets() {
    let (_dir, samples) = samples();
    let device = Device::flex();
    let batch: SampleBatch = SampleBatcher.batch(&samples, &device).expect("batch");
    let (b, m) = (3, samples[0].targets.len());
    let (w, h) = (
        samples[0].image.width as usize,
        samples[0].image.height as usize,
    );
    let lp = &samples[0].lidar_pillars;
    let rp = &samples[0].radar_pillars;
    let p = lp.grid_h * lp.grid_w;
    assert_eq!(batch.batch_size(), b);
    assert_eq!(batch.max_targets(), m);
    assert_eq!(batch.image_size, (w, h));
    assert_eq!(batch.grid, (lp.grid_h, lp.grid_w));
    assert_eq!(batch.image.dims(), [b, 3, h, w]);
    assert_eq!(
        batch.lidar_points.dims(),
        [b, p, lp.max_points, lp.num_features]
    );
    assert_eq!(batch.lidar_mask.dims(), [b, p, lp.max_points]);
    assert_eq!(
        batch.radar_points.dims(),
        [b, p, rp.max_points, rp.num_features]
    );
    assert_eq!(batch.radar_mask.dims(), [b, p, rp.max_points]);
    assert_eq!(batch.classes.dims(), [b, m]);
    assert_eq!(batch.boxes2d.dims(), [b, m, 4]);
    assert_eq!(batch.boxes3d.dims(), [b, m, BOX3_VALUES]);
    assert_eq!(batch.velocities.dims(), [b, m, 3]);
    assert_eq!(batch.valid.dims(), [b, m]);
    assert_eq!(batch.ignore.dims(), [b, m]);
    assert_eq!(batch.num_targets, vec![m, 1, 0]);
    assert_eq!(
        batch.meta,
        samples.iter().map(|s| s.meta.clone()).collect::<Vec<_>>()
    );
    assert_eq!(
        batch.keys,
        samples.iter().map(|s| s.key).collect::<Vec<_>>()
    );

    // The image, sample after sample.
    let img = floats(&batch.image);
    for (bi, s) in samples.iter().enumerate() {
        assert_eq!(
            &img[bi * 3 * h * w..(bi + 1) * 3 * h * w],
            &s.image.data[..]
        );
    }

    check_pillars(
        "LiDAR",
        &samples,
        |s| (&s.lidar_pillars, s.lidar.len()),
        &batch.lidar_points,
        &batch.lidar_mask,
    );
    check_pillars(
        "radar",
        &samples,
        |s| (&s.radar_pillars, s.radar.len()),
        &batch.radar_points,
        &batch.radar_mask,
    );

    // Targets: real slots first, padding after.
    let (classes, valid, ignore) = (
        ints(&batch.classes),
        bools(&batch.valid),
        bools(&batch.ignore),
    );
    let (b2, b3, vel) = (
        floats(&batch.boxes2d),
        floats(&batch.boxes3d),
        floats(&batch.velocities),
    );
    let close = |a: f32, b: f64| (a as f64 - b).abs() < 1e-5 * b.abs().max(1.0);
    for (bi, s) in samples.iter().enumerate() {
        for slot in 0..m {
            let k = bi * m + slot;
            let Some(t) = s.targets.get(slot) else {
                assert_eq!(classes[k], -1, "padding class");
                assert!(
                    !valid[k] && !ignore[k],
                    "padding is neither valid nor ignore"
                );
                assert!(b2[k * 4..(k + 1) * 4].iter().all(|&x| x == 0.0));
                assert!(b3[k * 8..(k + 1) * 8].iter().all(|&x| x == 0.0));
                assert!(vel[k * 3..(k + 1) * 3].iter().all(|&x| x == 0.0));
                continue;
            };
            assert_eq!(classes[k], t.class_index() as i64);
            assert!(valid[k]);
            assert_eq!(ignore[k], t.ignore);
            let (x1, y1, x2, y2) = (t.box2.x1, t.box2.y1, t.box2.x2, t.box2.y2);
            let (wf, hf) = (w as f64, h as f64);
            let want2 = [
                (x1 + x2) / 2.0 / wf,
                (y1 + y2) / 2.0 / hf,
                (x2 - x1) / wf,
                (y2 - y1) / hf,
            ];
            for (j, want) in want2.iter().enumerate() {
                assert!(
                    close(b2[k * 4 + j], *want),
                    "box2 {j}: {} vs {want}",
                    b2[k * 4 + j]
                );
                assert!((0.0..=1.0).contains(&b2[k * 4 + j]));
            }
            let c = &t.box3;
            let want3 = [
                c.center.x,
                c.center.y,
                c.center.z,
                c.size.x,
                c.size.y,
                c.size.z,
                t.rotation_y.sin(),
                t.rotation_y.cos(),
            ];
            for (j, want) in want3.iter().enumerate() {
                assert!(
                    close(b3[k * 8 + j], *want),
                    "box3 {j}: {} vs {want}",
                    b3[k * 8 + j]
                );
            }
            let want_v = [c.velocity.x, c.velocity.y, c.velocity.z];
            for (j, want) in want_v.iter().enumerate() {
                assert!(close(vel[k * 3 + j], *want));
            }
        }
    }

    // On the autodiff device too (what training uses).
    let ad = to_tensors(&samples, &Device::flex().autodiff()).expect("autodiff batch");
    assert_eq!(floats(&ad.lidar_points), floats(&batch.lidar_points));
}

#[test]
fn every_slot_padding_when_no_sample_has_targets() {
    let (_dir, mut samples) = samples();
    for s in &mut samples {
        s.targets.clear();
    }
    let batch = to_tensors(&samples[..2], &Device::flex()).expect("batch");
    assert_eq!(batch.classes.dims(), [2, 1]);
    assert_eq!(ints(&batch.classes), vec![-1, -1]);
    assert_eq!(bools(&batch.valid), vec![false, false]);
    assert_eq!(batch.num_targets, vec![0, 0]);
}

#[test]
fn samples_that_do_not_stack_are_errors() {
    let (_dir, samples) = samples();
    let device = Device::flex();
    let is_batch_error = |r: stalefusion_data::Result<SampleBatch>, what: &str| match r {
        Err(DataError::Batch(msg)) => msg,
        Err(e) => panic!("{what}: wrong error {e}"),
        Ok(_) => panic!("{what}: batched"),
    };

    // No samples.
    let msg = is_batch_error(to_tensors(&[], &device), "empty");
    assert!(msg.contains("no samples"), "{msg}");

    // Different image sizes.
    let mut other = samples.clone();
    let img = &mut other[1].image;
    img.width += 8;
    img.data = vec![0.0; 3 * img.width as usize * img.height as usize];
    let msg = is_batch_error(to_tensors(&other, &device), "image size");
    assert!(msg.contains("sample 1") && msg.contains("image"), "{msg}");

    // Image data not matching its size.
    let mut other = samples.clone();
    other[2].image.data.pop();
    let msg = is_batch_error(to_tensors(&other, &device), "image data");
    assert!(msg.contains("sample 2"), "{msg}");

    // A different pillar layout.
    let mut other = samples.clone();
    other[1].radar_pillars.max_points += 1;
    let msg = is_batch_error(to_tensors(&other, &device), "pillar layout");
    assert!(msg.contains("radar"), "{msg}");

    // Pillar arrays that disagree with their layout (no panic in `write_dense`).
    let mut other = samples.clone();
    let lp = &mut other[0].lidar_pillars;
    assert!(!lp.is_empty());
    lp.cells[0] = (lp.grid_h * lp.grid_w) as u32;
    let msg = is_batch_error(to_tensors(&other, &device), "cell out of the grid");
    assert!(msg.contains("LiDAR") && msg.contains("cell"), "{msg}");
    let mut other = samples.clone();
    other[0].lidar_pillars.features.pop();
    is_batch_error(to_tensors(&other, &device), "short features");
}
