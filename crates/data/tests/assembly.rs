//! Sample assembly against known answers on synthetic logs: motion compensation, labels at
//! `T_C`, the modes' frame choices and dt shifts, the augmentation statistics.

mod common;

use common::*;
use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{Dataset, Mode, Reference, Sample, SampleConfig, SampleKey};
use stalefusion_geom::{Nanos, secs_between};

fn open(path: &std::path::Path, mode: Mode) -> Dataset {
    open_with(path, mode, Reference::default())
}

fn open_with(path: &std::path::Path, mode: Mode, reference: Reference) -> Dataset {
    let cfg = SampleConfig {
        mode,
        reference,
        // The synthetic camera is 96 x 64: boxes of far objects are small.
        ignore: stalefusion_data::IgnoreRule {
            min_box_px: 1.0,
            ..Default::default()
        },
        ..SampleConfig::default()
    };
    Dataset::open(&[path], cfg).expect("dataset")
}

fn sample(ds: &Dataset, sweep: u32, camera: &str) -> Sample {
    let c = ds
        .cameras(0)
        .iter()
        .position(|n| *n == camera)
        .expect("camera") as u16;
    let key = SampleKey {
        log: 0,
        sweep,
        camera: c,
    };
    ds.sample(key, &mut ChaCha8Rng::seed_from_u64(1))
        .expect("sample")
}

fn cam_spec<'a>(spec: &'a Spec, name: &str) -> &'a CamSpec {
    spec.cameras
        .iter()
        .find(|c| c.name == name)
        .expect("camera")
}

/// Largest distance from any point of `a` to its nearest point in `b`, pixels.
fn worst_nearest(a: &[[f64; 2]], b: &[[f64; 2]]) -> f64 {
    a.iter()
        .map(|p| {
            b.iter()
                .map(|q| (p[0] - q[0]).hypot(p[1] - q[1]))
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max)
}

/// Pixels away from the image border (so rounding cannot move a point in or out).
fn inner(uv: &[[f32; 2]]) -> Vec<[f64; 2]> {
    uv.iter()
        .map(|p| [p[0] as f64, p[1] as f64])
        .filter(|&[u, v]| u > 0.02 && v > 0.02 && u < 95.98 && v < 63.98)
        .collect()
}

fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64
}

#[test]
fn lidar_and_radar_points_compensated_to_t_c_land_on_the_true_pixels() {
    let spec = Spec::default();
    let (_dir, path) = log(&spec);
    let ds = open(&path, Mode::Synchronized);
    let model = camera_model();
    let k = 6u64;
    for name in ["front", "left"] {
        let cam = cam_spec(&spec, name);
        let s = sample(&ds, k as u32, name);
        assert_eq!(s.meta.t_c, t_c(k, cam.heading), "phase-locked frame");
        let cfw = camera_from_world(&spec, cam, s.meta.t_c);
        // Independent answer: each world position at its own capture time, seen by the camera
        // at T_C (ego motion compensated, moving objects where they were at T_i).
        let mut expect = Vec::new();
        let mut naive_error: f64 = 0.0;
        let ego_from_cam = camera_extrinsic(cam);
        for (ti, w, _) in lidar_truth(&spec, k, t_l(k)) {
            let Ok((u, v)) = model.project(&(cfw * w)) else {
                continue;
            };
            if !(u > 0.02 && v > 0.02 && u < 95.98 && v < 63.98) {
                continue;
            }
            expect.push([u, v]);
            // Without compensation (sensor coordinates taken as if captured at T_C).
            let p = sensor_coords(&spec, &lidar_extrinsic(), ti, &w);
            let p = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let naive = ego_from_cam.inverse() * (lidar_extrinsic() * p);
            if let Ok((nu, nv)) = model.project(&naive) {
                naive_error = naive_error.max((nu - u).hypot(nv - v));
            }
        }
        let got = inner(&s.lidar.uv);
        assert!(
            expect.len() > 100,
            "{name}: {} points in view",
            expect.len()
        );
        assert!(got.len().abs_diff(expect.len()) <= 2);
        let err = worst_nearest(&expect, &got).max(worst_nearest(&got, &expect));
        assert!(err < 0.01, "{name}: compensated pixels off by {err} px");
        assert!(
            naive_error > 0.1,
            "{name}: the test must be sensitive to the compensation ({naive_error} px)"
        );
        // Camera-frame positions and dt of the features agree with the pixels and T_i.
        for i in 0..s.lidar.len() {
            let f = s.lidar.point(i);
            let (u, v) = model
                .project(&Point3::new(f[0] as f64, f[1] as f64, f[2] as f64))
                .expect("in view");
            assert!((u - s.lidar.uv[i][0] as f64).abs() < 1e-3);
            assert!((v - s.lidar.uv[i][1] as f64).abs() < 1e-3);
            let range = (f[0] as f64).hypot(f[1] as f64).hypot(f[2] as f64);
            assert!((f[4] as f64 - range).abs() < 1e-3);
            assert_eq!(f[5], s.lidar.dt[i]);
        }

        // Radar: a 1 s buffer, so up to a second (10 m) of ego motion is compensated.
        let t_r = s.meta.t_r.expect("radar buffer");
        let mut expect = Vec::new();
        let mut oldest: f64 = 0.0;
        for (j, tr) in radar_times(&spec).into_iter().enumerate() {
            for (ti, w, _) in radar_truth(&spec, j, tr) {
                if ti > t_r || ti + 1_000_000_000 <= t_r {
                    continue;
                }
                if let Ok((u, v)) = model.project(&(cfw * w))
                    && u > 0.02
                    && v > 0.02
                    && u < 95.98
                    && v < 63.98
                {
                    expect.push([u, v]);
                    oldest = oldest.max(secs_between(s.meta.t_c, ti));
                }
            }
        }
        if name == "front" {
            let got = inner(&s.radar.uv);
            assert!(got.len().abs_diff(expect.len()) <= 2);
            assert!(expect.len() > 20, "{} radar points", expect.len());
            assert!(oldest > 0.5, "buffer reaches {oldest} s back");
            let err = worst_nearest(&expect, &got).max(worst_nearest(&got, &expect));
            assert!(err < 0.01, "radar pixels off by {err} px");
            let dt = s.radar.column("dt").expect("dt");
            assert!(s.radar.point(0)[dt] > 0.0);
        }
    }
}

#[test]
fn labels_at_t_c_equal_the_truth_at_t_c() {
    let spec = Spec::default();
    let (_dir, path) = log(&spec);
    let ds = open(&path, Mode::Synchronized);
    let k = 5u64;
    for (name, ids) in [("front", vec![1u64, 2]), ("left", vec![3])] {
        let cam = cam_spec(&spec, name);
        let s = sample(&ds, k as u32, name);
        assert_eq!(s.meta.label_time, Some(t_l(k)));
        assert_ne!(s.meta.t_c, t_l(k));
        let got: Vec<u64> = s.targets.iter().map(|t| t.track_id).collect();
        assert_eq!(
            got, ids,
            "{name}: objects in view (track 4 is behind: dropped)"
        );
        let cfw = camera_from_world(&spec, cam, s.meta.t_c);
        for t in &s.targets {
            let agent = spec
                .agents
                .iter()
                .find(|a| a.track_id == t.track_id)
                .expect("agent");
            let truth = agent.box_at(s.meta.t_c).transformed(&cfw);
            let stale = agent.box_at(t_l(k)).transformed(&cfw);
            assert!(
                (t.box3.center - truth.center).norm() < 1e-3,
                "{name} track {}: {} vs {}",
                t.track_id,
                t.box3.center,
                truth.center
            );
            if agent.velocity.norm() > 5.0 {
                assert!(
                    (stale.center - truth.center).norm() > 0.1,
                    "advance matters"
                );
            }
            assert!((t.box3.size - truth.size).norm() < 1e-12);
            assert!((t.rotation_y - truth.rotation_y()).abs() < 1e-6);
            assert!((t.box3.velocity - truth.velocity).norm() < 1e-6);
            let b2 = truth.project_to_image(&camera_model()).expect("in view");
            assert!((t.box2.x1 - b2.x1).abs() < 0.01 && (t.box2.y2 - b2.y2).abs() < 0.01);
            assert_eq!(t.class, agent.class);
            let arr = t.box3_array();
            assert_eq!(arr[6], t.rotation_y as f32);
        }
        // Evidence: track 2 has no points (ignored), the others do.
        for t in &s.targets {
            if t.track_id == 2 {
                assert!(t.ignore && t.lidar_points == 0 && t.radar_points == 0);
            } else {
                assert!(!t.ignore, "track {} ignored: {t:?}", t.track_id);
                assert!(t.lidar_points >= 20, "{t:?}");
            }
        }
    }
}

#[test]
fn stale_camera_is_one_frame_older_and_dt_shifts_by_a_period() {
    let spec = Spec::default();
    let (_dir, path) = log(&spec);
    let sync = open(&path, Mode::Synchronized);
    let stale = open(
        &path,
        Mode::Stale {
            camera_s: 0.1,
            lidar_s: 0.0,
            radar_s: 0.0,
        },
    );
    // The first sweep has no older frame: not a sample of the stale mode.
    assert_eq!(stale.len(), sync.len() - 2);
    for k in [3u32, 7] {
        for name in ["front", "left"] {
            let a = sample(&sync, k, name);
            let b = sample(&stale, k, name);
            assert_eq!(b.meta.t_c, a.meta.t_c - PERIOD);
            assert_eq!(b.meta.t_c_on_time, a.meta.t_c);
            assert_eq!(b.meta.lidar_t_l, a.meta.lidar_t_l);
            assert!((b.meta.staleness.camera_s - 0.1).abs() < 1e-9);
            assert_eq!(b.meta.staleness.lidar_s, Some(0.0));
            assert_eq!(a.meta.staleness.camera_s, 0.0);
            // Synchronized: dt inside the sweep's range around zero.
            assert!(a.lidar.dt.iter().all(|&d| d > -0.1 && d <= 0.1));
            assert!(mean(&a.lidar.dt).abs() < 0.03, "{}", mean(&a.lidar.dt));
            // Stale camera: every point is about one period older relative to T_C.
            assert!(b.lidar.dt.iter().all(|&d| d > -0.2 && d <= 0.0));
            let shift = mean(&b.lidar.dt) - mean(&a.lidar.dt);
            assert!((shift + 0.1).abs() < 0.01, "dt shift {shift}");
        }
    }
    // Stale LiDAR: the sweep one period older, dt about +0.1 s.
    let stale_l = open(
        &path,
        Mode::Stale {
            camera_s: 0.0,
            lidar_s: 0.1,
            radar_s: 0.0,
        },
    );
    let a = sample(&sync, 5, "front");
    let b = sample(&stale_l, 5, "front");
    assert_eq!(b.meta.t_c, a.meta.t_c);
    assert_eq!(b.meta.lidar_t_l, Some(t_l(4)));
    assert!((b.meta.staleness.lidar_s.unwrap() - 0.1).abs() < 1e-9);
    let shift = mean(&b.lidar.dt) - mean(&a.lidar.dt);
    assert!((shift - 0.1).abs() < 0.01, "dt shift {shift}");
    // Stale LiDAR points of a moving object still count as its evidence.
    let car = b.targets.iter().find(|t| t.track_id == 1).expect("car");
    assert!(!car.ignore && car.lidar_points >= 20, "{car:?}");
    // Stale radar: the buffer ends at least radar_s earlier.
    let stale_r = open(
        &path,
        Mode::Stale {
            camera_s: 0.0,
            lidar_s: 0.0,
            radar_s: 0.2,
        },
    );
    let b = sample(&stale_r, 8, "front");
    let a = sample(&sync, 8, "front");
    let (ta, tb) = (a.meta.t_r.unwrap(), b.meta.t_r.unwrap());
    assert!(ta - tb >= 200_000_000 && ta - tb < 200_000_000 + 1_000_000_000 / 13 + 1);
    let rs = b.meta.staleness.radar_s.unwrap();
    assert!((rs - secs_between(ta, tb)).abs() < 1e-9);
    assert!(b.radar.dt.iter().all(|&d| d > 0.1));
    // Negative camera staleness: the frame one period newer, so the LiDAR is the stale one
    // relative to it (dt about +0.1 s).
    let newer = open(
        &path,
        Mode::Stale {
            camera_s: -0.1,
            lidar_s: 0.0,
            radar_s: 0.0,
        },
    );
    let a = sample(&sync, 5, "front");
    let b = sample(&newer, 5, "front");
    assert_eq!(b.meta.t_c, a.meta.t_c + PERIOD);
    assert_eq!(b.meta.lidar_t_l, a.meta.lidar_t_l);
    assert!((b.meta.staleness.lidar_s.unwrap() - 0.1).abs() < 1e-9);
    assert!(b.meta.staleness.camera_s.abs() < 1e-9);
    let shift = mean(&b.lidar.dt) - mean(&a.lidar.dt);
    assert!((shift - 0.1).abs() < 0.01, "dt shift {shift}");
}

#[test]
fn on_time_reference_keeps_points_and_labels_and_moves_only_the_image() {
    let spec = Spec::default();
    let (_dir, path) = log(&spec);
    let sync = open(&path, Mode::Synchronized);
    let stale = Mode::Stale {
        camera_s: 0.1,
        lidar_s: 0.0,
        radar_s: 0.0,
    };
    let on_time = open(&path, stale);
    let capture = open_with(&path, stale, Reference::Capture);
    let model = camera_model();
    let in_view = |cfw: &stalefusion_geom::Pose, w: &Point3<f64>| {
        model
            .project(&(cfw * w))
            .ok()
            .filter(|&(u, v)| u > 0.02 && v > 0.02 && u < 95.98 && v < 63.98)
    };
    for k in [3u32, 7] {
        for name in ["front", "left"] {
            let a = sample(&sync, k, name);
            let b = sample(&on_time, k, name);
            let c = sample(&capture, k, name);
            assert_eq!(b.meta.reference, Reference::OnTime);
            assert_eq!(b.meta.t_c, a.meta.t_c - PERIOD, "the older image");
            assert_eq!((a.meta.t_ref, b.meta.t_ref), (a.meta.t_c, a.meta.t_c));
            assert_eq!((c.meta.t_c, c.meta.t_ref), (b.meta.t_c, b.meta.t_c));
            // On time: points and labels are the synchronized sample's, bit for bit, but for
            // dt, which is measured against the older frame: one period less.
            assert_eq!(b.targets, a.targets);
            for (x, y) in [(&a.lidar, &b.lidar), (&a.radar, &b.radar)] {
                assert_eq!(x.len(), y.len());
                assert_eq!(x.uv, y.uv);
                let dt = x.num_features() - 1;
                for i in 0..x.len() {
                    let (p, q) = (x.point(i), y.point(i));
                    assert_eq!(p[..dt], q[..dt]);
                    let want = p[dt] as f64 - 0.1;
                    assert!((q[dt] as f64 - want).abs() < 1e-6, "{} vs {want}", q[dt]);
                }
            }
            // Against the truth: a static point is where the on-time camera sees it, and
            // where the stale image shows it only under `capture`; the two differ by the ego
            // motion between the two capture times.
            let cam = cam_spec(&spec, name);
            let cfw_on = camera_from_world(&spec, cam, a.meta.t_c);
            let cfw_stale = camera_from_world(&spec, cam, b.meta.t_c);
            let (got_on, got_capture) = (inner(&b.lidar.uv), inner(&c.lidar.uv));
            let mut moved: f64 = 0.0;
            let mut n = 0;
            for w in world_points(&spec) {
                let (Some(on), Some(old)) = (in_view(&cfw_on, &w), in_view(&cfw_stale, &w)) else {
                    continue;
                };
                let (on, old) = ([on.0, on.1], [old.0, old.1]);
                assert!(worst_nearest(&[on], &got_on) < 0.01, "{name}: {on:?}");
                assert!(
                    worst_nearest(&[old], &got_capture) < 0.01,
                    "{name}: {old:?}"
                );
                moved = moved.max((on[0] - old[0]).hypot(on[1] - old[1]));
                n += 1;
            }
            assert!(n > 50, "{name}: {n} static points in view");
            assert!(
                moved > 0.5,
                "{name}: ego motion moves the image by {moved} px"
            );
            // Labels: on time at the on-time T_C, under `capture` at the stale frame's.
            let car = |s: &Sample| {
                s.targets
                    .iter()
                    .find(|t| t.track_id == 1)
                    .map(|t| t.box3.center)
            };
            if let (Some(on), Some(old)) = (car(&b), car(&c)) {
                let agent = &spec.agents[0];
                assert_eq!(agent.track_id, 1);
                let truth = cfw_stale * agent.box_at(b.meta.t_c).center;
                assert!((old - truth).norm() < 1e-3, "{old} vs {truth}");
                let truth = cfw_on * agent.box_at(a.meta.t_c).center;
                assert!((on - truth).norm() < 1e-3, "{on} vs {truth}");
                assert!(
                    (on - old).norm() > 0.1,
                    "the conventions differ: {on} vs {old}"
                );
            }
        }
    }
}

#[test]
fn synchronized_radar_buffer_ends_at_the_newest_scan_before_t_l() {
    let spec = Spec::default();
    let (_dir, path) = log(&spec);
    let ds = open(&path, Mode::Synchronized);
    let s = sample(&ds, 9, "front");
    let want: Nanos = radar_times(&spec)
        .into_iter()
        .filter(|&t| t <= t_l(9))
        .max()
        .unwrap();
    assert_eq!(s.meta.t_r, Some(want));
    assert_eq!(s.meta.staleness.radar_s, Some(0.0));
    assert!(s.radar.dt.iter().all(|&d| d < 1.1));
}

/// Counts of (older, same, newer) camera frames of `augmented` samples over interior sweeps.
fn augmented_counts(path: &std::path::Path, p_s: f64, epochs: u64) -> (usize, usize, usize, usize) {
    let ds = open(
        path,
        Mode::Augmented {
            p_s,
            t_j: 0.1,
            radar_jitter: true,
        },
    );
    let sync = open(path, Mode::Synchronized);
    let (mut older, mut same, mut newer, mut radar_moved) = (0, 0, 0, 0);
    let last = ds.keys().iter().map(|k| k.sweep).max().unwrap();
    for epoch in 0..epochs {
        for (i, key) in ds.keys().iter().enumerate() {
            if key.sweep == 0 || key.sweep == last {
                continue;
            }
            let s = ds.sample_at(i, 42, epoch).expect("sample");
            let on_time = sync
                .sample(*key, &mut ChaCha8Rng::seed_from_u64(0))
                .expect("sync");
            let j = s.meta.jitter.expect("augmented draws");
            assert_eq!(j.stale, p_s == 1.0);
            assert_eq!(s.meta.lidar_t_l, on_time.meta.lidar_t_l, "LiDAR unchanged");
            assert_eq!(
                s.meta.label_time, on_time.meta.label_time,
                "labels unchanged"
            );
            match s.meta.t_c.cmp(&on_time.meta.t_c) {
                std::cmp::Ordering::Less => {
                    assert_eq!(s.meta.t_c, on_time.meta.t_c - PERIOD);
                    assert!(j.camera_s < -0.05);
                    assert!((s.meta.staleness.camera_s - 0.1).abs() < 1e-9);
                    older += 1;
                }
                std::cmp::Ordering::Equal => same += 1,
                std::cmp::Ordering::Greater => {
                    assert_eq!(s.meta.t_c, on_time.meta.t_c + PERIOD);
                    assert!(j.camera_s > 0.05);
                    // A newer frame makes the LiDAR the stale one.
                    assert!((s.meta.staleness.lidar_s.unwrap() - 0.1).abs() < 1e-9);
                    assert!(s.meta.staleness.camera_s.abs() < 1e-9);
                    newer += 1;
                }
            }
            if let Some(r) = j.radar_s {
                assert!(r.abs() <= 0.1);
                if s.meta.t_r != on_time.meta.t_r {
                    radar_moved += 1;
                }
            }
        }
    }
    (older, same, newer, radar_moved)
}

#[test]
fn augmentation_statistics_follow_the_jitter_distribution() {
    let spec = Spec {
        sweeps: 10,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let (older, same, newer, radar_moved) = augmented_counts(&path, 1.0, 60);
    let n = (older + same + newer) as f64;
    assert!(n >= 900.0);
    // Binomial tolerance: 4.5 standard deviations.
    for (count, p) in [(older, 0.25), (same, 0.5), (newer, 0.25)] {
        let sd = (n * p * (1.0 - p)).sqrt();
        assert!(
            (count as f64 - n * p).abs() < 4.5 * sd,
            "{count} of {n} (expected {})",
            n * p
        );
    }
    assert!(
        radar_moved as f64 > 0.5 * n,
        "radar buffer end jittered: {radar_moved}"
    );
    let (older, same, newer, radar_moved) = augmented_counts(&path, 0.0, 3);
    assert_eq!((older, newer, radar_moved), (0, 0, 0));
    assert!(same > 0);
}

#[test]
fn on_vehicle_uses_what_had_arrived_and_reports_staleness() {
    let spec = Spec {
        // Frame 6 of the front camera arrives 150 ms late.
        late_frames: vec![(0, 6, 150 * MS)],
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    // Budget 50 ms: LiDAR (30 ms) and camera (25 ms) of the sweep have arrived.
    let ds = open(&path, Mode::OnVehicle { budget_s: 0.05 });
    let s = sample(&ds, 4, "front");
    assert_eq!(s.meta.decision_time, Some(t_l(4) + 50 * MS));
    assert_eq!(s.meta.lidar_t_l, Some(t_l(4)));
    assert_eq!(s.meta.t_c, t_c(4, 0.0));
    assert_eq!(s.meta.staleness.camera_s, 0.0);
    assert_eq!(s.meta.staleness.lidar_s, Some(0.0));
    // The late frame: the previous one is used, one period stale.
    let s = sample(&ds, 6, "front");
    assert_eq!(s.meta.t_c, t_c(5, 0.0));
    assert!((s.meta.staleness.camera_s - 0.1).abs() < 1e-9);
    // Budget 20 ms: the sweep has not arrived, the previous one is used.
    let ds = open(&path, Mode::OnVehicle { budget_s: 0.02 });
    let s = sample(&ds, 4, "front");
    assert_eq!(s.meta.lidar_t_l, Some(t_l(3)));
    assert!((s.meta.staleness.lidar_s.unwrap() - 0.1).abs() < 1e-9);
    // Radar: only scans arrived by d (15 ms delay).
    let d = t_l(4) + 20 * MS;
    let want = radar_times(&spec)
        .into_iter()
        .filter(|&t| t + 15 * MS <= d)
        .max();
    assert_eq!(s.meta.t_r, want);
}

#[test]
fn lost_frames_leave_out_synchronized_samples_but_not_on_vehicle_ones() {
    let spec = Spec {
        lost_frames: vec![(0, 5)],
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let sync = open(&path, Mode::Synchronized);
    assert_eq!(sync.len(), 2 * spec.sweeps as usize - 1);
    assert!(
        sync.report()
            .iter()
            .any(|r| r.contains("cannot be assembled"))
    );
    let ov = open(&path, Mode::OnVehicle { budget_s: 0.05 });
    assert_eq!(ov.len(), 2 * spec.sweeps as usize);
    let s = sample(&ov, 5, "front");
    assert_eq!(s.meta.t_c, t_c(4, 0.0));
}

#[test]
fn lidars_are_merged_and_dt_ablation_removes_the_column() {
    let spec = Spec {
        second_lidar: true,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let ds = open(&path, Mode::Synchronized);
    let s = sample(&ds, 4, "front");
    let per_sweep = lidar_truth(&spec, 4, t_l(4)).len();
    assert_eq!(s.lidar_stats.input, 2 * per_sweep);
    assert!(s.lidar.len() > lidar_truth(&spec, 4, t_l(4)).len() / 8);
    let cfg = SampleConfig {
        dt_feature: false,
        ..SampleConfig::default()
    };
    let ds2 = Dataset::open(&[&path], cfg).expect("dataset");
    let s2 = ds2
        .sample(s.key, &mut ChaCha8Rng::seed_from_u64(1))
        .expect("sample");
    assert_eq!(s2.lidar.num_features(), 5);
    assert_eq!(s2.radar.num_features(), 7);
    assert_eq!(s2.lidar_pillars.num_features, 10);
    assert_eq!(s2.lidar.len(), s.lidar.len());
    for i in 0..s.lidar.len() {
        assert_eq!(s2.lidar.point(i), &s.lidar.point(i)[..5]);
    }
}

#[test]
fn pillars_of_a_sample_hold_every_point_once() {
    let spec = Spec::default();
    let (_dir, path) = log(&spec);
    let cfg = SampleConfig {
        lidar_points_per_pillar: 4,
        ..SampleConfig::default()
    };
    let ds = Dataset::open(&[&path], cfg).expect("dataset");
    let s = ds
        .sample(ds.keys()[4], &mut ChaCha8Rng::seed_from_u64(3))
        .expect("sample");
    let p = &s.lidar_pillars;
    assert_eq!((p.grid_h, p.grid_w), (8, 12));
    let kept: usize = (0..p.len()).map(|i| p.count(i)).sum();
    assert!(p.dropped > 0, "some cells overflow N = 4");
    assert_eq!(kept + p.dropped, s.lidar.len());
    let mut seen = vec![false; s.lidar.len()];
    for (slot, &i) in p.point_index.iter().enumerate() {
        if i == u32::MAX {
            continue;
        }
        assert!(!seen[i as usize]);
        seen[i as usize] = true;
        let (row, col) = p.cell_of(slot / p.max_points);
        let uv = s.lidar.uv[i as usize];
        assert_eq!(((uv[1] / 8.0) as usize, (uv[0] / 8.0) as usize), (row, col));
    }
}

#[test]
fn stats_summarize_objects_points_and_staleness() {
    let spec = Spec {
        sweeps: 5,
        ..Spec::default()
    };
    let (_dir, path) = log(&spec);
    let ds = open(
        &path,
        Mode::Stale {
            camera_s: 0.1,
            lidar_s: 0.0,
            radar_s: 0.0,
        },
    );
    let mut stats = stalefusion_data::Stats::default();
    for i in 0..ds.len() {
        stats.add(&ds.sample_at(i, 0, 0).expect("sample"));
    }
    assert_eq!(stats.samples, ds.len());
    assert!(stats.positives[0] > 0 && stats.ignored[2] > 0, "{stats}");
    assert!((stats.camera_staleness_s.mean() - 0.1).abs() < 1e-9);
    assert_eq!(stats.camera_staleness_s.fraction_above(0.05), 1.0);
    assert_eq!(stats.lidar_staleness_s.quantile(1.0), 0.0);
    // Front camera: T_C - T_L = -0.05 - 0.1; left: -0.025 - 0.1.
    assert!((stats.t_c_minus_t_l_s.quantile(0.0) + 0.15).abs() < 1e-6);
    assert!((stats.t_c_minus_t_l_s.quantile(1.0) + 0.125).abs() < 1e-6);
    assert!(stats.to_string().contains("camera staleness"));
}
