//! Does the 3D head use the LiDAR depth well? For the detections of a trained model that are
//! right in 2D (same class, IoU >= 0.5 with a non-ignored object), the predicted depth's error
//! against two readouts of the LiDAR under the detection's own final 2D box: the nearest point
//! of its centre cell, and the same plus a per-class offset (the surface-to-centre distance)
//! measured on the calibration logs. If the readout with the offset is much closer than the
//! prediction, the head loses what the points say (a start read under a poor initial box, or
//! refinement noise); if not, the points themselves are wrong for those objects (occlusion).
//!
//! `cargo build --release --workspace --example depth_readout`, then
//! `target/release/examples/depth_readout --config <run.toml> --checkpoint <model> [--samples N]`
//! (the model's calibrated score thresholds; the validation logs only measure).

use std::path::PathBuf;

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{Dataset, Mode, Sample, SampleConfig, to_tensors};
use stalefusion_detector::config::STRIDE;
use stalefusion_detector::model::LIDAR_DEPTH_FEATURE;
use stalefusion_geom::Class;
use stalefusion_run::evaluate::{key_seed, spread};
use stalefusion_run::{RunConfig, model, sources};

/// Per detection right in 2D: (class index, true z, predicted z, readout z; infinite
/// without a point, and left out of every statistic).
type Row = (usize, f64, f64, f64);

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = None;
    let mut checkpoint = None;
    let mut samples = 600usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--config" => config = args.next().map(PathBuf::from),
            "--checkpoint" => checkpoint = args.next().map(PathBuf::from),
            "--samples" => samples = args.next().ok_or("--samples N")?.parse()?,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let config = config.ok_or("--config <run.toml>")?;
    let checkpoint = checkpoint.ok_or("--checkpoint <model>")?;
    let cfg = RunConfig::load(&config)?;
    let logs = sources::resolve(&cfg.data, &|_, _| {})?;
    let device = Device::flex();
    let (detector, model_cfg) = model::load(&checkpoint, &device)?;
    let sample_cfg = SampleConfig {
        mode: Mode::Synchronized,
        ..cfg.data.sample.clone()
    };
    let measure = |logs: &[PathBuf]| -> Result<Vec<Row>, Box<dyn std::error::Error>> {
        let ds = Dataset::open(logs, sample_cfg.clone())?;
        let keys = ds.keys();
        let chosen: Vec<_> = spread(keys.len(), samples)
            .into_iter()
            .map(|i| keys[i])
            .collect();
        let mut rows = Vec::new();
        for chunk in chosen.chunks(4) {
            let batch: Vec<Sample> = chunk
                .iter()
                .filter_map(|&k| {
                    ds.sample(k, &mut ChaCha8Rng::seed_from_u64(key_seed(k)))
                        .ok()
                })
                .collect();
            if batch.is_empty() {
                continue;
            }
            let tensors = to_tensors(&batch, &device)?;
            let detections = detector.detect(&tensors, &[], &model_cfg)?;
            for (s, dets) in batch.iter().zip(detections) {
                let nearest = s.lidar_pillars.nearest_per_cell(LIDAR_DEPTH_FEATURE);
                let (gh, gw) = (s.lidar_pillars.grid_h, s.lidar_pillars.grid_w);
                for d in dets {
                    let best = s
                        .targets
                        .iter()
                        .filter(|t| !t.ignore && t.class == d.class)
                        .map(|t| (t.box2.iou(&d.box2), t))
                        .filter(|(iou, _)| *iou >= 0.5)
                        .max_by(|a, b| a.0.total_cmp(&b.0));
                    let Some((_, t)) = best else { continue };
                    let (cx, cy) = ((d.box2.x1 + d.box2.x2) / 2.0, (d.box2.y1 + d.box2.y2) / 2.0);
                    let stride = STRIDE as f64;
                    let r = ((cy / stride).max(0.0) as usize).min(gh - 1);
                    let c = ((cx / stride).max(0.0) as usize).min(gw - 1);
                    rows.push((
                        t.class_index(),
                        t.box3.center.z,
                        d.box3.center.z,
                        nearest[r * gw + c],
                    ));
                }
            }
        }
        Ok(rows)
    };
    let calib = measure(&logs.calib)?;
    let val = measure(&logs.val)?;
    let quantile = |v: &mut Vec<f64>, f: f64| {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * f) as usize]
    };
    println!(
        "class | right in 2D (val) | predicted |dz| median / p90 | readout |dz| | readout + calib offset |dz| | offset | no point"
    );
    for class in Class::ALL {
        let k = class.index();
        let mut offsets: Vec<f64> = calib
            .iter()
            .filter(|r| r.0 == k && r.3.is_finite())
            .map(|r| r.1 - r.3)
            .collect();
        let offset = quantile(&mut offsets, 0.5);
        let of = |f: &dyn Fn(&Row) -> f64| -> Vec<f64> {
            val.iter()
                .filter(|r| r.0 == k)
                .map(f)
                .filter(|e| e.is_finite())
                .collect()
        };
        let mut predicted = of(&|r| (r.2 - r.1).abs());
        let mut readout = of(&|r| (r.3 - r.1).abs());
        let mut corrected = of(&|r| (r.3 + offset - r.1).abs());
        let n = val.iter().filter(|r| r.0 == k).count();
        println!(
            "{} | {n} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} / {:.2} | {:+.2} m | {}",
            class.name(),
            quantile(&mut predicted, 0.5),
            quantile(&mut predicted, 0.9),
            quantile(&mut readout, 0.5),
            quantile(&mut readout, 0.9),
            quantile(&mut corrected, 0.5),
            quantile(&mut corrected, 0.9),
            offset,
            n - readout.len(),
        );
    }
    Ok(())
}
