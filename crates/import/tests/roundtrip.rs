//! A simulated segment exported as a nuScenes dataroot and imported back: the import checked
//! against the simulator's own log (poses, points and their times, images, radar, labels),
//! the data pipeline on the sparse keyframes, and the official devkit's reading of the same
//! dataroot (`scripts/interop/nuscenes_devkit.py`) against ours.

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::Point3;
use serde_json::Value;
use stalefusion_data::{Dataset, LabelTiming, Mode, SampleConfig};
use stalefusion_geom::{Nanos, Pose};
use stalefusion_import::nuscenes::{
    ExportOptions, ImportOptions, Tables, export_logs, import_scenes,
};
use stalefusion_logs::LogReader;
use stalefusion_logs::types::names;
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::simulate_segment;

const VERSION: &str = "v1.0-mini";

/// A 1.5 s segment (15 sweeps at 10 Hz) with two cameras and two radars.
fn simulate(dir: &Path) -> PathBuf {
    let mut cfg = SimConfig {
        duration_s: 1.5,
        segments: 1,
        seed: 5,
        ..SimConfig::default()
    };
    cfg.rig
        .cameras
        .retain(|c| c.name == "front" || c.name == "front_left");
    cfg.rig.radars.truncate(2);
    let path = dir.join("segment_0000.mcap");
    simulate_segment(&cfg, 0, &path, &|_| {}).expect("simulate");
    path
}

/// The simulator's log, its export and the import of that: `(sim log, dataroot, imported log)`.
fn round_trip(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let sim = simulate(dir);
    let root = dir.join("dataroot");
    let s =
        export_logs(std::slice::from_ref(&sim), &root, &ExportOptions::default()).expect("export");
    assert_eq!((s.scenes, s.samples), (1, 3), "{s:?}");
    let tables = Tables::load(&root, VERSION).expect("tables");
    let out = dir.join("imported");
    // The simulator's LiDAR turns counter-clockwise at 10 Hz, its sweep ending behind.
    let opts = ImportOptions {
        lidar_clockwise: false,
        lidar_period_s: 0.1,
        ..ImportOptions::default()
    };
    let summaries = import_scenes(&tables, VERSION, &[], &out, &opts, &|_, _| {}).expect("import");
    assert_eq!(summaries.len(), 1);
    (sim, root, summaries[0].path.clone())
}

fn translation_gap(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

#[test]
fn an_exported_segment_imports_back_to_the_simulators_log() {
    let dir = tempfile::tempdir().unwrap();
    let (sim_path, _, imp_path) = round_trip(dir.path());
    let sim = LogReader::open(&sim_path).unwrap();
    let imp = LogReader::open(&imp_path).unwrap();
    assert_eq!(imp.path().file_stem().unwrap(), "segment_0000");

    // Extrinsics and intrinsics come back; rolling-shutter timing does not (not in the schema).
    for frame in ["lidar_top", "cam_front", "cam_front_left"] {
        let (a, b) = (sim.extrinsic(frame).unwrap(), imp.extrinsic(frame).unwrap());
        assert!(translation_gap(&a, &b) < 1e-9 && a.rotation.angle_to(&b.rotation) < 1e-9);
    }
    for cam in ["front", "front_left"] {
        let (a, b) = (
            sim.camera_info(cam).unwrap().unwrap().model,
            imp.camera_info(cam).unwrap().unwrap().model,
        );
        assert_eq!(
            (a.width, a.height, a.fx, a.cy),
            (b.width, b.height, b.fx, b.cy)
        );
        assert_eq!(b.row_time_s, 0.0);
    }

    // Every sweep: the same points (turned to nuScenes' axes and back), poses within the
    // microsecond rounding of nuScenes' timestamps, per-point times from the azimuth.
    let sweeps = sim.lidar_sweeps("top");
    assert_eq!(imp.lidar_sweeps("top").len(), sweeps.len());
    let mut time_errors = Vec::new();
    for (a, b) in sweeps.iter().zip(imp.lidar_sweeps("top")) {
        let (a, b) = (sim.lidar_sweep(a).unwrap(), imp.lidar_sweep(b).unwrap());
        assert!(a.t_l.abs_diff(b.t_l) <= 500, "{} {}", a.t_l, b.t_l);
        let (pa, pb) = (
            sim.ego_track().at(a.t_l).unwrap(),
            imp.ego_track().at(b.t_l).unwrap(),
        );
        assert!(translation_gap(&pa, &pb) < 1e-4);
        assert_eq!(a.points.len(), b.points.len());
        for (p, q) in a.points.iter().zip(&b.points) {
            for i in 0..3 {
                assert!((p.xyz[i] - q.xyz[i]).abs() < 1e-4, "{p:?} {q:?}");
            }
            assert!((p.intensity - q.intensity).abs() < 1e-6);
            assert_eq!(p.ring, q.ring);
            time_errors.push((p.t - q.t).abs());
        }
    }
    // The azimuth gives the firing time to within an azimuth column; only points at the seam
    // (and beams of a mount that is not level) may land on the other side.
    time_errors.sort_by(f32::total_cmp);
    let median = time_errors[time_errors.len() / 2];
    let p99 = time_errors[time_errors.len() * 99 / 100];
    assert!(
        median < 2e-4 && p99 < 1e-3,
        "median {median} s, p99 {p99} s"
    );

    // Images byte for byte, radar points with the Doppler back from the radial velocity.
    for cam in ["front", "front_left"] {
        let (fa, fb) = (sim.camera_frames(cam), imp.camera_frames(cam));
        assert_eq!(fa.len(), fb.len());
        for (a, b) in fa.iter().zip(fb) {
            let (a, b) = (sim.camera_frame(a).unwrap(), imp.camera_frame(b).unwrap());
            assert!(a.t_c.abs_diff(b.t_c) <= 500 && a.jpeg == b.jpeg);
        }
    }
    for radar in sim.radars() {
        let (sa, sb) = (sim.radar_scans(&radar), imp.radar_scans(&radar));
        assert_eq!(sa.len(), sb.len(), "{radar}");
        for (a, b) in sa.iter().zip(sb) {
            let (a, b) = (sim.radar_scan(a).unwrap(), imp.radar_scan(b).unwrap());
            assert_eq!(a.points.len(), b.points.len());
            for (p, q) in a.points.iter().zip(&b.points) {
                assert_eq!((p.xyz, p.rcs), (q.xyz, q.rcs));
                assert!((p.doppler - q.doppler).abs() < 1e-4, "{p:?} {q:?}");
            }
        }
    }

    // Labels at the keyframes (sweeps 0, 5, 10) only; the boxes the simulator's, velocities
    // the devkit's centre differences of the neighbouring keyframes.
    let keys: Vec<Nanos> = [0, 5, 10].iter().map(|&k| sweeps[k].publish_time).collect();
    let sets: Vec<_> = imp
        .labels()
        .iter()
        .map(|e| imp.label_set(e).unwrap())
        .collect();
    assert_eq!(sets.len(), 3);
    let truth: Vec<_> = keys
        .iter()
        .map(|&t| sim.labels_closest(t).unwrap().unwrap())
        .collect();
    for (k, (got, want)) in sets.iter().zip(&truth).enumerate() {
        assert!(got.t.abs_diff(keys[k]) <= 500);
        assert_eq!(got.objects.len(), want.objects.len());
        for (g, w) in got.objects.iter().zip(&want.objects) {
            assert_eq!(g.class, w.class);
            assert!((g.box3.center - w.box3.center).norm() < 1e-9);
            assert!((g.box3.size - w.box3.size).norm() < 1e-9);
            assert!(g.box3.rotation.angle_to(&w.box3.rotation) < 1e-9);
            // The centre difference over the keyframes around this one.
            let at = |j: usize| {
                truth
                    .get(j)?
                    .objects
                    .iter()
                    .find(|o| o.track_id == w.track_id)
                    .map(|o| (o.box3.center, truth[j].t))
            };
            let here = Some((w.box3.center, want.t));
            let (first, last) = (k.checked_sub(1).and_then(at).or(here), at(k + 1).or(here));
            let (Some((c0, t0)), Some((c1, t1))) = (first, last) else {
                unreachable!()
            };
            let v = if t1 > t0 {
                (c1 - c0) / ((t1 - t0) as f64 * 1e-9)
            } else {
                nalgebra::Vector3::zeros()
            };
            assert!(
                (g.box3.velocity - v).norm() < 1e-3,
                "{:?} {v:?}",
                g.box3.velocity
            );
        }
    }

    // The data pipeline: keyframe sweeps only by default; every sweep between the first and
    // last keyframe when interpolating, with the keyframes' own boxes unchanged.
    let open = |labels: LabelTiming| {
        let cfg = SampleConfig {
            mode: Mode::Synchronized,
            labels,
            ..SampleConfig::default()
        };
        Dataset::open(&[&imp_path], cfg).expect("dataset")
    };
    let key_sweeps = |ds: &Dataset| {
        let mut s: Vec<u32> = ds.keys().iter().map(|k| k.sweep).collect();
        s.dedup();
        s
    };
    let keyframes = open(LabelTiming::Keyframes);
    let interpolated = open(LabelTiming::Interpolated);
    assert_eq!(key_sweeps(&keyframes), [0, 5, 10]);
    assert_eq!(key_sweeps(&interpolated), (0..=10).collect::<Vec<u32>>());
    // Both cameras at every sweep: a 10 Hz camera phase-locked to a 10 Hz LiDAR.
    assert_eq!(keyframes.len(), 6);
    // The on-vehicle mode replays arrival times, which an imported log does not have.
    let cfg = SampleConfig {
        mode: Mode::OnVehicle { budget_s: 0.05 },
        ..SampleConfig::default()
    };
    let Err(e) = Dataset::open(&[&imp_path], cfg) else {
        panic!("an on-vehicle dataset over a log without arrival times")
    };
    assert!(e.to_string().contains("arrival times"), "{e}");
}

/// The Python with the devkit: `STALEFUSION_DEVKIT_PYTHON`, the workspace's `.venv-devkit`
/// (made by .ci/run from scripts/interop/devkit-requirements.txt), or `python3`.
fn devkit_python() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let candidates = [
        std::env::var_os("STALEFUSION_DEVKIT_PYTHON").map(PathBuf::from),
        Some(root.join(".venv-devkit/bin/python")),
        Some(PathBuf::from("python3")),
    ];
    candidates.into_iter().flatten().find(|py| {
        Command::new(py)
            .args(["-c", "import nuscenes.nuscenes"])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

fn f64_point(xyz: [f32; 3]) -> Point3<f64> {
    Point3::from(xyz.map(f64::from))
}

fn point(v: &Value) -> Point3<f64> {
    let f = |i: usize| v[i].as_f64().unwrap();
    Point3::new(f(0), f(1), f(2))
}

#[test]
fn the_devkit_reads_the_exported_dataroot_as_the_import_does() {
    let Some(python) = devkit_python() else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but no Python has the nuScenes devkit (pip install -r \
             scripts/interop/devkit-requirements.txt into .venv-devkit)"
        );
        eprintln!("notice: the nuScenes devkit is not installed; cross-check skipped");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (_, root, imp_path) = round_trip(dir.path());
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/interop/nuscenes_devkit.py");
    let out = Command::new(&python)
        .arg(&script)
        .args([
            "--dataroot".as_ref(),
            root.as_os_str(),
            "--version".as_ref(),
            VERSION.as_ref(),
        ])
        .output()
        .expect("run the devkit script");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let devkit: Value = serde_json::from_slice(&out.stdout).expect("devkit JSON");
    let imp = LogReader::open(&imp_path).unwrap();
    let track = imp.ego_track();
    let samples = devkit.as_array().unwrap();
    assert_eq!(samples.len(), 3);
    let (mut boxes, mut points) = (0usize, 0usize);
    for s in samples {
        let t = s["timestamp"].as_u64().unwrap() * 1000;
        // LiDAR: the keyframe sweep's points in the global frame.
        let sweep = imp.lidar_sweep_closest("top", t).unwrap().unwrap();
        assert_eq!(sweep.t_l, t);
        let world = track.at(t).unwrap() * imp.extrinsic("lidar_top").unwrap();
        let theirs = s["lidar"].as_array().unwrap();
        assert_eq!(theirs.len(), sweep.points.len());
        for (p, q) in sweep.points.iter().zip(theirs) {
            let ours = world * f64_point(p.xyz);
            assert!((ours - point(q)).norm() < 1e-3, "{ours:?} {q}");
            points += 1;
        }
        // Radar: each channel's keyframe scan.
        for (channel, theirs) in s["radar"].as_object().unwrap() {
            let name = channel.trim_start_matches("RADAR_").to_ascii_lowercase();
            let e = imp
                .radar_scans(&name)
                .iter()
                .min_by_key(|e| e.publish_time.abs_diff(t))
                .copied()
                .unwrap();
            let scan = imp.radar_scan(&e).unwrap();
            let world =
                track.at(scan.t_r).unwrap() * imp.extrinsic(&names::radar_frame(&name)).unwrap();
            let theirs = theirs.as_array().unwrap();
            assert_eq!(theirs.len(), scan.points.len(), "{channel}");
            for (p, q) in scan.points.iter().zip(theirs) {
                let ours = world * f64_point(p.xyz);
                assert!((ours - point(q)).norm() < 1e-3, "{channel}: {ours:?} {q}");
            }
        }
        // Cameras: the boxes in the camera frame at the image's time, and their projections.
        let labels = imp.labels_closest(t).unwrap().unwrap();
        for (channel, cam) in s["cameras"].as_object().unwrap() {
            let name = channel.trim_start_matches("CAM_").to_ascii_lowercase();
            let t_c = cam["timestamp"].as_u64().unwrap() * 1000;
            let model = imp.camera_info(&name).unwrap().unwrap().model;
            let cam_from_world = (track.at(t_c).unwrap()
                * imp.extrinsic(&names::camera_frame(&name)).unwrap())
            .inverse();
            for b in cam["boxes"].as_array().unwrap() {
                let g = point(&b["global_center"]);
                let label = labels
                    .objects
                    .iter()
                    .find(|l| (l.box3.center - g).norm() < 1e-6)
                    .expect("the devkit's box is one of ours");
                let in_cam = label.box3.transformed(&cam_from_world);
                assert!((in_cam.center - point(&b["center"])).norm() < 1e-6);
                let v = &b["velocity"];
                if v[0].as_f64().is_some_and(f64::is_finite) {
                    assert!(
                        (label.box3.velocity - nalgebra::Vector3::from(point(v).coords)).norm()
                            < 1e-3
                    );
                }
                let corners = in_cam.corners();
                if corners.iter().any(|c| c.z < 0.1) {
                    continue; // the devkit's normalized projection is meaningless behind the camera
                }
                let uv: Vec<(f64, f64)> = corners
                    .iter()
                    .map(|c| model.project_unbounded(c).unwrap())
                    .collect();
                let hull = [
                    uv.iter().map(|p| p.0).fold(f64::INFINITY, f64::min),
                    uv.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
                    uv.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max),
                    uv.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
                ];
                for (i, h) in hull.iter().enumerate() {
                    let d = b["hull"][i].as_f64().unwrap();
                    assert!(
                        (h - d).abs() < 1e-3,
                        "{channel}: hull {hull:?} against {}",
                        b["hull"]
                    );
                }
                boxes += 1;
            }
        }
    }
    assert!(
        points > 1000 && boxes >= 3,
        "{points} points, {boxes} boxes compared"
    );
}
