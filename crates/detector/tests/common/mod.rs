//! Simulated samples for the detector's tests: a short segment of the default world seen by
//! the front camera at a reduced resolution (so the tiny model steps in well under a second).
#![allow(dead_code)]

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{Dataset, Sample, SampleConfig};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

/// Image size of the test camera (multiples of 32).
pub const WIDTH: u32 = 256;
pub const HEIGHT: u32 = 128;

pub fn sim_config(seed: u64) -> SimConfig {
    let mut cfg = SimConfig {
        duration_s: 1.5,
        segments: 1,
        seed,
        ..SimConfig::default()
    };
    cfg.rig.cameras.retain(|c| c.name == "front");
    for cam in &mut cfg.rig.cameras {
        cam.width = WIDTH;
        cam.height = HEIGHT;
    }
    cfg.rig.radars.truncate(2);
    cfg
}

/// Simulates one segment into `dir` and returns its dataset.
pub fn dataset(dir: &std::path::Path, seed: u64) -> Dataset {
    dataset_with(dir, seed, SampleConfig::default())
}

/// [`dataset`] assembled with `sample_cfg`.
pub fn dataset_with(dir: &std::path::Path, seed: u64, sample_cfg: SampleConfig) -> Dataset {
    let cfg = sim_config(seed);
    let path = dir.join("segment.mcap");
    simulate_segment(&cfg, 0, &path, &|_| {}).expect("simulate");
    Dataset::open(&[&path], sample_cfg).expect("dataset")
}

/// The `n` samples with the most non-ignored targets (ties: earlier first).
pub fn busiest_samples(ds: &Dataset, n: usize) -> Vec<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut all: Vec<Sample> = ds
        .keys()
        .iter()
        .map(|&key| ds.sample(key, &mut rng).expect("sample"))
        .collect();
    let positives = |s: &Sample| s.targets.iter().filter(|t| !t.ignore).count();
    all.sort_by_key(|s| std::cmp::Reverse(positives(s)));
    all.truncate(n);
    assert!(
        all.iter().all(|s| positives(s) > 0),
        "the test segment needs objects in view: {:?}",
        all.iter().map(positives).collect::<Vec<_>>()
    );
    all
}
