//! The loader: seeded order, the same batches for any worker count, bounded open logs.

mod common;

use common::*;
use stalefusion_data::{Dataset, Loader, LoaderConfig, Mode, SampleConfig};
use std::sync::Arc;

fn augmented() -> SampleConfig {
    SampleConfig {
        mode: Mode::Augmented {
            p_s: 0.5,
            t_j: 0.1,
            radar_jitter: true,
        },
        // Small pillars, so subsampling draws from the random stream too.
        lidar_points_per_pillar: 2,
        radar_points_per_pillar: 1,
        ..SampleConfig::default()
    }
}

/// `(batch index, sample indices, digests)` of an epoch.
fn run(ds: &Arc<Dataset>, workers: usize, epoch: u64) -> Vec<(usize, Vec<usize>, Vec<u64>)> {
    let cfg = LoaderConfig {
        batch_size: 5,
        shuffle: true,
        log_window: 16,
        seed: 11,
        workers,
        prefetch: 2,
        drop_last: false,
    };
    Loader::new(ds.clone(), cfg, epoch)
        .expect("loader")
        .map(|b| {
            assert!(b.failed.is_empty(), "{:?}", b.failed);
            (
                b.index,
                b.indices,
                b.samples.iter().map(|s| s.digest()).collect(),
            )
        })
        .collect()
}

#[test]
fn batches_are_the_same_for_any_number_of_workers() {
    let spec = Spec {
        sweeps: 6,
        ..Spec::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let paths: Vec<_> = (0..2)
        .map(|i| {
            let p = dir.path().join(format!("seg_{i}.mcap"));
            write(&spec, &p);
            p
        })
        .collect();
    let ds = Arc::new(Dataset::open(&paths, augmented()).expect("dataset"));
    assert_eq!(ds.len(), 24);
    let a = run(&ds, 0, 0);
    assert_eq!(a.len(), 5, "24 samples in batches of 5");
    assert_eq!(a.last().map(|b| b.1.len()), Some(4));
    assert_eq!(a, run(&ds, 1, 0));
    assert_eq!(a, run(&ds, 3, 0));
    // Every sample once per epoch.
    let mut all: Vec<usize> = a.iter().flat_map(|b| b.1.clone()).collect();
    all.sort_unstable();
    assert_eq!(all, (0..24).collect::<Vec<_>>());
    // Another epoch: another order and other draws.
    let b = run(&ds, 2, 1);
    assert_ne!(a[0].1, b[0].1);
    let digest_of = |r: &[(usize, Vec<usize>, Vec<u64>)], i: usize| {
        r.iter()
            .find_map(|(_, ids, d)| ids.iter().position(|&x| x == i).map(|p| d[p]))
            .expect("sample")
    };
    let changed = (0..24)
        .filter(|&i| digest_of(&a, i) != digest_of(&b, i))
        .count();
    assert!(changed > 12, "{changed} samples differ between epochs");
    // The same sample made directly equals the loader's.
    let s = ds.sample_at(a[1].1[2], 11, 0).expect("sample");
    assert_eq!(s.digest(), a[1].2[2]);
    // A loader started mid-epoch (a resumed run) yields exactly the remaining batches.
    for workers in [0, 2] {
        let cfg = LoaderConfig {
            batch_size: 5,
            seed: 11,
            workers,
            ..LoaderConfig::default()
        };
        let rest: Vec<(usize, Vec<usize>, Vec<u64>)> = Loader::starting_at(ds.clone(), cfg, 0, 3)
            .expect("loader")
            .map(|b| {
                (
                    b.index,
                    b.indices,
                    b.samples.iter().map(|s| s.digest()).collect(),
                )
            })
            .collect();
        assert_eq!(rest, a[3..].to_vec(), "workers {workers}");
    }
}

#[test]
fn a_dataset_keeps_a_bounded_number_of_logs_open() {
    let spec = Spec {
        sweeps: 3,
        ..Spec::default()
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let paths: Vec<_> = (0..3)
        .map(|i| {
            let p = dir.path().join(format!("seg_{i}.mcap"));
            write(&spec, &p);
            p
        })
        .collect();
    let wide = Arc::new(Dataset::open(&paths, augmented()).expect("dataset"));
    let narrow = Arc::new(
        Dataset::open(&paths, augmented())
            .expect("dataset")
            .with_open_readers(1),
    );
    let a = run(&wide, 0, 0);
    let b = run(&narrow, 2, 0);
    assert_eq!(a, b);
    assert_eq!(wide.readers_opened(), 3);
    assert!(narrow.readers_opened() > 3, "{}", narrow.readers_opened());
}

#[test]
fn dropping_a_loader_early_stops_its_workers() {
    let spec = Spec {
        sweeps: 6,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let ds = Arc::new(Dataset::open(&[&path], augmented()).expect("dataset"));
    let cfg = LoaderConfig {
        batch_size: 2,
        workers: 2,
        prefetch: 1,
        drop_last: true,
        ..LoaderConfig::default()
    };
    let mut loader = Loader::new(ds.clone(), cfg.clone(), 0).expect("loader");
    assert_eq!(loader.num_batches(), 6);
    assert_eq!(loader.next().map(|b| b.samples.len()), Some(2));
    drop(loader); // joins the producer; must not hang
    let cfg = LoaderConfig {
        batch_size: 5,
        ..cfg
    };
    assert_eq!(Loader::new(ds, cfg, 0).expect("loader").count(), 2);
}
