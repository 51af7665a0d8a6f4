//! Sensor model timings on the demo street (~200 objects): one LiDAR sweep, one camera frame
//! (render, JPEG, both), one radar scan, and one simulated second of the whole default rig on
//! one thread. Run: `cargo bench -p stalefusion-sim --bench sensors -- --quick`.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_geom::Nanos;
use stalefusion_sim::scene::World;
use stalefusion_sim::sensors::demo::{demo_time, demo_world};
use stalefusion_sim::sensors::{
    default_rig, encode_jpeg, render_frame, render_image, simulate_scan, simulate_sweep,
};
use std::hint::black_box;
use std::time::Duration;

fn sensors(c: &mut Criterion) {
    let span = 4.0;
    let world = demo_world(1, span);
    let t = demo_time(span);
    let (lidars, cameras, radars) = default_rig();
    let lidar = &lidars[0];
    let cam = &cameras[0];
    let side_cam = &cameras[1];
    let radar = &radars[0];
    let corner = &radars[1];
    let mut rng = ChaCha8Rng::seed_from_u64(1);

    let mut g = c.benchmark_group("sensors");
    g.sample_size(20)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    g.bench_function("lidar_sweep", |b| {
        b.iter(|| simulate_sweep(&world, lidar, &lidar.mount.pose(), black_box(t), &mut rng))
    });
    g.bench_function("camera_render_front", |b| {
        b.iter(|| {
            render_image(
                &world,
                cam,
                &cam.mount.camera_pose(),
                black_box(t),
                &mut rng,
            )
        })
    });
    g.bench_function("camera_render_side", |b| {
        b.iter(|| {
            render_image(
                &world,
                side_cam,
                &side_cam.mount.camera_pose(),
                black_box(t),
                &mut rng,
            )
        })
    });
    let img = render_image(&world, cam, &cam.mount.camera_pose(), t, &mut rng);
    g.bench_function("camera_jpeg", |b| {
        b.iter(|| encode_jpeg(black_box(&img.rgb), cam.jpeg_quality))
    });
    g.bench_function("camera_frame_front", |b| {
        b.iter(|| {
            render_frame(
                &world,
                cam,
                &cam.mount.camera_pose(),
                black_box(t),
                &mut rng,
            )
        })
    });
    g.bench_function("radar_scan_front", |b| {
        b.iter(|| simulate_scan(&world, radar, &radar.mount.pose(), black_box(t), &mut rng))
    });
    g.bench_function("radar_scan_corner", |b| {
        b.iter(|| simulate_scan(&world, corner, &corner.mount.pose(), black_box(t), &mut rng))
    });
    g.finish();

    // One simulated second of the default rig: every sweep, frame and scan it produces.
    let mut g = c.benchmark_group("rig");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(8))
        .warm_up_time(Duration::from_millis(500));
    g.bench_function("one_simulated_second", |b| {
        b.iter(|| one_second(&world, t, &mut rng))
    });
    g.finish();
}

/// Every sweep, frame (JPEG included) and scan the default rig produces in the second
/// `[t - 0.5 s, t + 0.5 s]`, on this thread. Returns a checksum so nothing is optimized away.
fn one_second(world: &World, t: Nanos, rng: &mut ChaCha8Rng) -> usize {
    let (lidars, cameras, radars) = default_rig();
    let t0 = t - 500_000_000;
    let mut n = 0usize;
    for l in &lidars {
        let period = l.period_ns();
        for k in 1..=l.rate_hz.round() as u64 {
            n += simulate_sweep(world, l, &l.mount.pose(), t0 + k * period, rng)
                .points
                .len();
        }
    }
    for c in &cameras {
        for k in 1..=10u64 {
            let f = render_frame(world, c, &c.mount.camera_pose(), t0 + k * 100_000_000, rng);
            n += f.frame.jpeg.len();
        }
    }
    for r in &radars {
        let period = (1e9 / r.rate_hz) as u64;
        for k in 0..r.rate_hz.floor() as u64 {
            n += simulate_scan(world, r, &r.mount.pose(), t0 + k * period, rng)
                .points
                .len();
        }
    }
    n
}

/// The same one-second rig workload on the procedural world generator's default world (the
/// world the simulator really renders), if it generates.
fn generated_world(c: &mut Criterion) {
    let config = stalefusion_sim::world::WorldConfig::default();
    let world = match stalefusion_sim::world::generate(&config, 1, 0, 6.0) {
        Ok(w) => w,
        Err(e) => {
            eprintln!("generated world unavailable, skipped: {e}");
            return;
        }
    };
    let t = 3_000_000_000;
    let (lidars, cameras, radars) = default_rig();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    eprintln!("generated world: {} objects", world.objects.len());
    let mut g = c.benchmark_group("generated_world");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(5))
        .warm_up_time(Duration::from_millis(500));
    let (lidar, cam, radar) = (&lidars[0], &cameras[0], &radars[0]);
    g.bench_function("lidar_sweep", |b| {
        b.iter(|| simulate_sweep(&world, lidar, &lidar.mount.pose(), black_box(t), &mut rng))
    });
    g.bench_function("camera_frame_front", |b| {
        b.iter(|| {
            render_frame(
                &world,
                cam,
                &cam.mount.camera_pose(),
                black_box(t),
                &mut rng,
            )
        })
    });
    g.bench_function("camera_frames_all_six", |b| {
        b.iter(|| {
            cameras
                .iter()
                .map(|c| {
                    render_frame(&world, c, &c.mount.camera_pose(), black_box(t), &mut rng)
                        .frame
                        .jpeg
                        .len()
                })
                .sum::<usize>()
        })
    });
    g.bench_function("radar_scan_front", |b| {
        b.iter(|| simulate_scan(&world, radar, &radar.mount.pose(), black_box(t), &mut rng))
    });
    g.bench_function("one_simulated_second", |b| {
        b.iter(|| one_second(&world, t, &mut rng))
    });
    g.finish();
}

criterion_group!(benches, sensors, generated_world);
criterion_main!(benches);
