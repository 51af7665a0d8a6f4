//! Samples per second of sample assembly on one core, and where the time goes.
//!
//! Input: one simulated 2 s segment of the default rig (`SimConfig::default()`: one 32-beam
//! LiDAR, six 384 x 192 rolling-shutter cameras, five radars, nominal latencies): 20 sweeps x
//! 6 cameras = 120 samples. Every sample: read (chunk decompression + decoding), JPEG decode
//! and normalization, point transforms (motion compensation), projection, labels, pillar
//! binning. The radar scans of an open log are decoded once and cached, so after the first
//! pass the radar read is nearly free.
//!
//! Run: `cargo bench -p stalefusion-data --bench pipeline`; the time split is printed first.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use stalefusion_data::{Dataset, Mode, SampleConfig, StageTimes, epoch_order};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

fn report(name: &str, ds: &Dataset, order: &[usize]) {
    let mut sum = StageTimes::default();
    let (mut lidar, mut radar) = (0usize, 0usize);
    let start = Instant::now();
    for &i in order {
        let s = ds.sample_at(i, 0, 0).expect("sample");
        sum.add(&s.times);
        lidar += s.lidar.len();
        radar += s.radar.len();
    }
    let wall = start.elapsed();
    let n = order.len() as f64;
    let ms = |d: Duration| d.as_secs_f64() * 1e3 / n;
    let pct = |d: Duration| 100.0 * d.as_secs_f64() / sum.total.as_secs_f64();
    let other = sum.total.saturating_sub(
        sum.read() + sum.jpeg + sum.transform + sum.projection + sum.labels + sum.pillars,
    );
    eprintln!(
        "\n{name}: {:.0} samples/s on one core ({:.3} ms/sample; {:.0} LiDAR + {:.0} radar points in view)",
        n / wall.as_secs_f64(),
        wall.as_secs_f64() * 1e3 / n,
        lidar as f64 / n,
        radar as f64 / n
    );
    for (stage, d) in [
        ("read camera frame", sum.read_camera),
        ("read LiDAR sweep", sum.read_lidar),
        ("read radar buffer", sum.read_radar),
        ("read labels", sum.read_labels),
        ("JPEG decode + normalize", sum.jpeg),
        ("point transforms", sum.transform),
        ("projection + features", sum.projection),
        ("labels", sum.labels),
        ("pillar binning", sum.pillars),
        ("other (selection, alloc)", other),
    ] {
        eprintln!("  {stage:<28} {:7.3} ms  {:5.1} %", ms(d), pct(d));
    }
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("bench.mcap");
    let cfg = SimConfig {
        duration_s: 2.0,
        segments: 1,
        ..SimConfig::default()
    };
    simulate_segment(&cfg, 0, &path, &|_| {}).expect("simulate");
    let sync = Dataset::open(&[&path], SampleConfig::default()).expect("dataset");
    let aug = Dataset::open(
        &[&path],
        SampleConfig {
            mode: Mode::Augmented {
                p_s: 0.5,
                t_j: 0.1,
                radar_jitter: true,
            },
            ..SampleConfig::default()
        },
    )
    .expect("dataset");
    let n = sync.len();
    let in_order: Vec<usize> = (0..n).collect();
    let shuffled = epoch_order(aug.len(), 1, 0, true);
    // Warm the page cache, then report the split.
    report("warm-up", &sync, &in_order);
    report("synchronized, in order", &sync, &in_order);
    report("augmented, shuffled", &aug, &shuffled);

    let mut g = c.benchmark_group("pipeline");
    g.throughput(Throughput::Elements(1));
    g.sample_size(20);
    g.bench_function("sample/synchronized/in_order", |b| {
        let mut i = 0;
        b.iter(|| {
            let s = sync.sample_at(i % n, 0, 0).expect("sample");
            i += 1;
            black_box(s)
        })
    });
    g.bench_function("sample/augmented/shuffled", |b| {
        let mut i = 0;
        b.iter(|| {
            let s = aug
                .sample_at(shuffled[i % shuffled.len()], 0, 0)
                .expect("sample");
            i += 1;
            black_box(s)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
