//! The models shipped under `models/` (Table 1's baseline and augmented `small` models, trained
//! by `scripts/reproduce_table.sh`): each loads with the sample config it was trained with,
//! finds the objects of a fixed simulated frame of a validation city, and gives the
//! detections recorded in its `reference_detections.json` (the same classes, boxes within
//! centimetres, scores within 0.02: the CPU's instruction set changes the last bits).
//!
//! `STALEFUSION_BLESS=1 cargo test --release --test shipped_models` rewrites the reference
//! files after the models were replaced on purpose.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{Dataset, Reference, Sample, to_tensors};
use stalefusion_geom::{Class, Detection};
use stalefusion_run::evaluate::{ground_truth, key_seed};
use stalefusion_run::model::{ModelSource, load, locate};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

const MODELS: [&str; 2] = ["baseline", "augmented"];
/// Detections at least this confident are compared (those near a class threshold may come and
/// go with the last bits of the arithmetic).
const COMPARE_ABOVE: f32 = 0.4;
/// Detections this confident are recorded in the reference file.
const RECORD_ABOVE: f32 = 0.2;
const SCORE_TOL: f32 = 0.02;
const CENTER_TOL_M: f64 = 0.05;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The fixed frame: the front camera one second into segment 4 of the benchmark dataset's
/// config (a validation city: every 5th segment, counting from 1).
fn frame(dir: &Path, sample_cfg: stalefusion_data::SampleConfig) -> Sample {
    let mut sim = SimConfig::load(&repo().join("configs/sim/benchmark.toml")).expect("sim config");
    sim.duration_s = 2.0;
    let path = dir.join("segment_0004.mcap");
    if !path.exists() {
        simulate_segment(&sim, 4, &path, &|_| {}).expect("simulate");
    }
    let ds = Dataset::open(&[&path], sample_cfg).expect("dataset");
    let key = *ds
        .keys()
        .iter()
        .find(|k| k.sweep == 10 && k.camera == 0)
        .expect("sweep 10 of the front camera");
    let mut rng = ChaCha8Rng::seed_from_u64(key_seed(key));
    ds.sample(key, &mut rng).expect("sample")
}

fn detections(model_dir: &Path, sim_dir: &Path) -> (Vec<Detection>, Sample) {
    let source = locate(model_dir).expect("a model directory");
    assert!(matches!(source, ModelSource::Model(_)), "{source:?}");
    let sample_cfg = source
        .trained_sample_config()
        .expect("run.toml")
        .expect("the model's run.toml beside it");
    assert_eq!(sample_cfg.reference, Reference::OnTime);
    let device = Device::flex();
    let (model, cfg) = load(model_dir, &device).expect("load");
    let sample = frame(sim_dir, sample_cfg);
    let batch = to_tensors(std::slice::from_ref(&sample), &device).expect("batch");
    let mut dets = model.detect(&batch, &[], &cfg).expect("detect");
    (dets.remove(0), sample)
}

/// Whether `d` has a counterpart in `others` (same class, centre and score close).
fn matched(d: &Detection, others: &[Detection]) -> bool {
    others.iter().any(|o| {
        o.class == d.class
            && (o.score - d.score).abs() <= SCORE_TOL
            && (o.box3.center - d.box3.center).norm() <= CENTER_TOL_M
    })
}

fn describe(d: &[Detection]) -> String {
    d.iter()
        .map(|d| {
            let c = d.box3.center;
            format!(
                "{:?} {:.3} ({:.2}, {:.2}, {:.2})",
                d.class, d.score, c.x, c.y, c.z
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Asserts that every detection of `these` has a counterpart in `others`.
fn assert_each_matched(
    name: &str,
    what: &str,
    these: &[Detection],
    others_are: &str,
    others: &[Detection],
) {
    for d in these {
        assert!(
            matched(d, others),
            "{name}: {what} {}; {others_are}: {}",
            describe(&[*d]),
            describe(others)
        );
    }
}

#[test]
fn shipped_models_find_the_objects_of_a_fixed_frame_as_recorded() {
    let sim_dir = tempfile::tempdir().expect("tempdir");
    let bless = std::env::var_os("STALEFUSION_BLESS").is_some();
    for name in MODELS {
        let dir = repo().join("models").join(name);
        let (dets, sample) = detections(&dir, sim_dir.path());
        let reference_path = dir.join("reference_detections.json");
        if bless {
            let keep: Vec<Detection> = dets
                .iter()
                .filter(|d| d.score >= RECORD_ABOVE)
                .copied()
                .collect();
            let json = serde_json::to_string_pretty(&keep).expect("json");
            std::fs::write(&reference_path, json).expect("write the reference");
        }
        let text = std::fs::read_to_string(&reference_path).expect("reference_detections.json");
        let reference: Vec<Detection> = serde_json::from_str(&text).expect("reference json");
        println!("{name}: {}", describe(&dets));

        // The model is a trained one: most cars of the frame are found within the 2 m rule.
        let cars: Vec<_> = ground_truth(&sample)
            .into_iter()
            .filter(|g| g.class == Class::Car && !g.ignore)
            .collect();
        let found = cars
            .iter()
            .filter(|g| {
                dets.iter().any(|d| {
                    d.class == Class::Car
                        && d.score >= COMPARE_ABOVE
                        && ((d.box3.center.x - g.box3.center.x).powi(2)
                            + (d.box3.center.z - g.box3.center.z).powi(2))
                        .sqrt()
                            <= 2.0
                })
            })
            .count();
        assert!(
            cars.len() >= 2 && 2 * found >= cars.len(),
            "{name}: {found} of {} cars found",
            cars.len()
        );

        // Unchanged: every confident detection on either side has its counterpart.
        let now: Vec<Detection> = dets
            .iter()
            .filter(|d| d.score >= COMPARE_ABOVE)
            .copied()
            .collect();
        let then: Vec<Detection> = reference
            .iter()
            .filter(|d| d.score >= COMPARE_ABOVE)
            .copied()
            .collect();
        assert!(
            !then.is_empty(),
            "{name}: the reference holds no confident detection"
        );
        assert_each_matched(name, "new detection", &now, "recorded", &reference);
        assert_each_matched(name, "recorded detection (gone)", &then, "now", &dets);
    }
}
