//! Bad input: missing modalities, NaN points, empty datasets, damaged logs. Nothing panics;
//! samples say what they lack, errors say why.

mod common;

use common::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{DataError, Dataset, Loader, LoaderConfig, Mode, SampleConfig, SampleKey};
use stalefusion_logs::LogReader;
use std::path::PathBuf;
use std::sync::Arc;

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(9)
}

#[test]
fn a_log_without_radar_gives_samples_with_empty_radar_and_a_warning() {
    let spec = Spec {
        radar: false,
        sweeps: 4,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let ds = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    assert_eq!(ds.len(), 8);
    assert!(ds.report().iter().any(|r| r.contains("no radar topic")));
    for &key in ds.keys() {
        let s = ds.sample(key, &mut rng()).expect("sample");
        assert!(s.radar.is_empty() && s.radar_pillars.is_empty());
        assert_eq!(s.radar.num_features(), 8);
        assert_eq!(s.meta.t_r, None);
        assert_eq!(s.meta.staleness.radar_s, None);
        assert!(!s.lidar.is_empty());
        assert!(
            s.warnings.iter().any(|w| w.contains("no radar topic")),
            "{:?}",
            s.warnings
        );
    }
}

#[test]
fn nan_points_are_dropped_counted_and_warned_about_once() {
    let spec = Spec {
        nan_points: 50,
        sweeps: 4,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let ds = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    let key = SampleKey {
        log: 0,
        sweep: 0,
        camera: 0,
    };
    let s = ds.sample(key, &mut rng()).expect("sample");
    assert_eq!(s.lidar_stats.non_finite, 50);
    assert!(s.lidar.features.iter().all(|x| x.is_finite()));
    let w: Vec<&String> = s
        .warnings
        .iter()
        .filter(|w| w.contains("non-finite"))
        .collect();
    assert_eq!(w.len(), 1, "{:?}", s.warnings);
    assert!(w[0].contains("50"), "{}", w[0]);
    // Later sweeps are clean.
    let s = ds
        .sample(SampleKey { sweep: 2, ..key }, &mut rng())
        .expect("sample");
    assert!(s.warnings.is_empty(), "{:?}", s.warnings);
}

#[test]
fn empty_datasets_are_errors_that_say_why() {
    let none: Vec<PathBuf> = Vec::new();
    let e = Dataset::open(&none, SampleConfig::default()).unwrap_err();
    assert!(matches!(e, DataError::EmptyDataset(_)));
    assert!(e.to_string().contains("no logs given"), "{e}");

    let dir = tempfile::tempdir().expect("tempdir");
    let e = Dataset::open_dir(dir.path(), SampleConfig::default()).unwrap_err();
    assert!(e.to_string().contains("no .mcap logs"), "{e}");

    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"this is not a log at all").expect("write");
    let no_cams = dir.path().join("no_cams.mcap");
    write(
        &Spec {
            cameras: Vec::new(),
            sweeps: 3,
            ..Spec::default()
        },
        &no_cams,
    );
    let e = Dataset::open(&[&junk, &no_cams], SampleConfig::default()).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("none of the 2 logs"), "{msg}");
    assert!(
        msg.contains("junk.mcap") && msg.contains("not an MCAP log"),
        "{msg}"
    );
    assert!(
        msg.contains("no_cams.mcap") && msg.contains("no usable camera"),
        "{msg}"
    );

    let cfg = SampleConfig {
        stride: 0,
        ..SampleConfig::default()
    };
    let e = Dataset::open(&[&no_cams], cfg).unwrap_err();
    assert!(matches!(e, DataError::Config(_)), "{e}");

    // A camera asked for by name that no log has.
    let (_d, good) = log(&Spec {
        sweeps: 3,
        ..Spec::default()
    });
    let cfg = SampleConfig {
        cameras: vec!["rear".into()],
        ..SampleConfig::default()
    };
    let e = Dataset::open(&[&good], cfg).unwrap_err();
    assert!(e.to_string().contains("camera rear"), "{e}");
}

#[test]
fn unreadable_logs_are_left_out_and_reported() {
    let dir = tempfile::tempdir().expect("tempdir");
    let junk = dir.path().join("a_junk.mcap");
    std::fs::write(&junk, b"nope").expect("write");
    let good = dir.path().join("b_good.mcap");
    write(
        &Spec {
            sweeps: 3,
            ..Spec::default()
        },
        &good,
    );
    let ds = Dataset::open_dir(dir.path(), SampleConfig::default()).expect("dataset");
    assert_eq!(ds.logs(), vec![good.as_path()]);
    assert!(
        ds.report()
            .iter()
            .any(|r| r.contains("a_junk.mcap") && r.contains("left out"))
    );
    let e = ds
        .sample(
            SampleKey {
                log: 3,
                sweep: 0,
                camera: 0,
            },
            &mut rng(),
        )
        .unwrap_err();
    assert!(matches!(e, DataError::OutOfRange { .. }));
}

#[test]
fn a_damaged_log_reports_damage_and_still_yields_its_intact_samples() {
    let spec = Spec {
        sweeps: 8,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    // Corrupt the middle of the chunk holding sweep 5 (a sweep has a chunk of its own).
    let (range, chunk_start) = {
        let r = LogReader::open(&path).expect("open");
        let e = r.lidar_sweeps("top")[5];
        let range = r.record_range(&e);
        (range.clone(), range.start)
    };
    let mut bytes = std::fs::read(&path).expect("read");
    let mid = ((range.start + range.end) / 2) as usize;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5A;
    }
    std::fs::write(&path, &bytes).expect("write");

    let ds = Arc::new(Dataset::open(&[&path], SampleConfig::default()).expect("dataset"));
    assert_eq!(ds.len(), 16, "the index is intact");
    let loader = Loader::new(
        ds.clone(),
        LoaderConfig {
            batch_size: 4,
            shuffle: false,
            workers: 2,
            ..LoaderConfig::default()
        },
        0,
    )
    .expect("loader");
    let (mut ok, mut failed) = (0, Vec::new());
    for b in loader {
        ok += b.samples.len();
        failed.extend(b.failed);
    }
    assert_eq!(ok, 14);
    assert_eq!(failed.len(), 2);
    for (i, why) in &failed {
        assert_eq!(ds.keys()[*i].sweep, 5);
        assert!(why.contains(&format!("byte offset {chunk_start}")), "{why}");
    }
    let damage = ds.damage();
    assert!(!damage.is_empty());
    assert!(
        damage[0].contains(&path.display().to_string()),
        "{damage:?}"
    );
}

#[test]
fn a_truncated_log_yields_the_samples_before_the_cut() {
    let spec = Spec {
        sweeps: 8,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let bytes = std::fs::read(&path).expect("read");
    std::fs::write(&path, &bytes[..bytes.len() * 6 / 10]).expect("write");
    let ds = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    assert!(ds.len() >= 4 && ds.len() < 16, "{} samples", ds.len());
    for &key in ds.keys() {
        let s = ds.sample(key, &mut rng());
        assert!(s.is_ok(), "{key:?}: {:?}", s.err());
    }
}

#[test]
fn on_vehicle_without_any_arrived_lidar_warns() {
    let spec = Spec {
        sweeps: 4,
        lidar_delay: 400 * MS,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let cfg = SampleConfig {
        mode: Mode::OnVehicle { budget_s: 0.05 },
        ..SampleConfig::default()
    };
    let ds = Dataset::open(&[&path], cfg).expect("dataset");
    let s = ds.sample(ds.keys()[0], &mut rng()).expect("sample");
    assert!(s.lidar.is_empty());
    assert_eq!(s.meta.lidar_t_l, None);
    assert!(
        s.warnings
            .iter()
            .any(|w| w.contains("no sweep had arrived")),
        "{:?}",
        s.warnings
    );
}
