//! Simulation speed of a whole segment with the default rig on one core: world generation,
//! every sensor, the latency model, and the zstd-compressed log. Reports simulated seconds per
//! wall second (`cargo bench -p stalefusion-sim --bench segment`).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;
use std::time::Duration;

const SIM_SECONDS: f64 = 2.0;

fn segment(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("bench.mcap");
    let cfg = SimConfig {
        segments: 1,
        duration_s: SIM_SECONDS,
        ..SimConfig::default()
    };
    // One core: the figure is per core; segments run in parallel across cores.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let mut group = c.benchmark_group("simulate");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(30));
    // Throughput in "elements" = simulated milliseconds, so criterion's elem/s / 1000 is the
    // simulated seconds per wall second.
    group.throughput(Throughput::Elements((SIM_SECONDS * 1000.0) as u64));
    group.bench_function("default_rig_2s_segment_1_core", |b| {
        b.iter(|| {
            pool.install(|| simulate_segment(&cfg, 0, &path, &|_| {}))
                .expect("simulate");
        })
    });
    group.finish();
}

criterion_group!(benches, segment);
criterion_main!(benches);
