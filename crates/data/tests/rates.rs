//! A log at nuScenes' rates rather than the simulator's 10 Hz phase lock: a 20 Hz LiDAR, a
//! 12 Hz camera that fires as the LiDAR crosses its centre at the 2 Hz keyframes and runs
//! free between them, labels at the keyframes only. Which sweeps make samples, with which
//! frame, and the staleness of a stale frame at the camera's own period.

mod common;

use std::collections::BTreeMap;

use common::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{Dataset, LabelTiming, Mode, SampleConfig};
use stalefusion_geom::Nanos;
use stalefusion_logs::LogWriter;
use stalefusion_logs::types::{CameraFrame, Message, Transform, names};

const LIDAR_PERIOD: Nanos = 50 * MS;
/// 1/12 s.
const CAMERA_PERIOD: Nanos = 83_333_333;
/// The camera fires this long before the sweep it is locked to ends (its centre is crossed
/// half a rotation before the rotation ends behind the car).
const PHASE: Nanos = 25 * MS;
const SWEEPS: u64 = 41;
/// A keyframe every 10 sweeps (2 Hz).
const KEY_EVERY: u64 = 10;

fn t_l20(k: u64) -> Nanos {
    T0 + (k + 1) * LIDAR_PERIOD
}

/// The camera's capture times: locked to every keyframe sweep, 12 Hz between.
fn camera_times() -> Vec<Nanos> {
    let mut out = Vec::new();
    for key in (0..SWEEPS).step_by(KEY_EVERY as usize) {
        let start = t_l20(key) - PHASE;
        let next = t_l20(key + KEY_EVERY) - PHASE;
        let mut t = start;
        while t + CAMERA_PERIOD / 2 < next && t <= t_l20(SWEEPS - 1) {
            out.push(t);
            t += CAMERA_PERIOD;
        }
    }
    out
}

fn write_log(path: &std::path::Path) {
    let spec = Spec {
        cameras: vec![Spec::default().cameras[0].clone()],
        ..Spec::default()
    };
    let model = camera_model();
    let mut w = LogWriter::create(path).expect("create");
    let statics = vec![
        (names::lidar_frame("top"), lidar_extrinsic()),
        (
            names::camera_frame("front"),
            camera_extrinsic(&spec.cameras[0]),
        ),
    ];
    w.write_rig(&statics, &[("front".to_string(), model)], T0 - 500 * MS)
        .expect("rig");
    let mut meta = BTreeMap::new();
    meta.insert("primary_lidar".to_string(), "top".to_string());
    w.write_metadata("stalefusion.segment", &meta)
        .expect("meta");
    let mut msgs: Vec<(Nanos, Message)> = Vec::new();
    let mut t = T0 - 1_100 * MS;
    while t <= t_l20(SWEEPS - 1) + 200 * MS {
        let tf = Transform {
            t,
            parent: names::WORLD.into(),
            child: names::EGO.into(),
            pose: ego_pose_with(spec.speed, spec.yaw_rate, t),
        };
        msgs.push((t, Message::Transform(tf)));
        t += 10 * MS;
    }
    for k in 0..SWEEPS {
        let tl = t_l20(k);
        msgs.push((
            tl,
            Message::Lidar(sweep(&spec, "top", &lidar_extrinsic(), k, tl)),
        ));
        if k % KEY_EVERY == 0 {
            msgs.push((tl, Message::Labels(labels_at(&spec, tl))));
        }
    }
    let bytes = jpeg(&model);
    for tc in camera_times() {
        let frame = CameraFrame {
            name: "front".into(),
            t_c: tc,
            jpeg: bytes.clone(),
        };
        msgs.push((tc, Message::Camera(frame)));
    }
    msgs.sort_by_key(|m| m.0);
    for (t, m) in &msgs {
        w.write(m, *t).expect("write");
    }
    w.finish().expect("finish");
}

fn open(path: &std::path::Path, mode: Mode, labels: LabelTiming) -> Dataset {
    let cfg = SampleConfig {
        mode,
        labels,
        ..SampleConfig::default()
    };
    Dataset::open(&[path], cfg).expect("dataset")
}

#[test]
fn a_20_hz_lidar_pairs_with_a_12_hz_camera_by_capture_time() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rates.mcap");
    write_log(&path);
    let frames = camera_times();

    // Interpolated labels: every sweep between keyframes whose phase-locked time T_L - 25 ms
    // has a frame within half a LiDAR period (the nearest frame, found here by brute force).
    let ds = open(&path, Mode::Synchronized, LabelTiming::Interpolated);
    let nearest = |t: Nanos| *frames.iter().min_by_key(|&&f| f.abs_diff(t)).unwrap();
    let expected: Vec<u32> = (0..=(SWEEPS - 1) / KEY_EVERY * KEY_EVERY)
        .filter(|&k| nearest(t_l20(k) - PHASE).abs_diff(t_l20(k) - PHASE) < LIDAR_PERIOD / 2)
        .map(|k| k as u32)
        .collect();
    let got: Vec<u32> = ds.keys().iter().map(|k| k.sweep).collect();
    assert_eq!(got, expected);
    // 12 of every 20 sweeps (the camera's rate over the LiDAR's), the keyframes among them.
    assert_eq!(expected.len(), 6 * 4 + 1, "{expected:?}");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for (i, &key) in ds.keys().iter().enumerate() {
        let s = ds.sample(key, &mut rng).expect("sample");
        let k = u64::from(key.sweep);
        assert_eq!(s.meta.t_c, nearest(t_l20(k) - PHASE), "sample {i}");
        assert_eq!(s.meta.staleness.camera_s, 0.0);
        // Between keyframes the labels are interpolated to the sweep (then moved to T_C).
        let label_time = s.meta.label_time.expect("labelled");
        assert_eq!(label_time, t_l20(k));
        assert!(!s.targets.is_empty());
    }

    // Keyframe labels: the keyframe sweeps only.
    let ds = open(&path, Mode::Synchronized, LabelTiming::Keyframes);
    let got: Vec<u32> = ds.keys().iter().map(|k| k.sweep).collect();
    assert_eq!(got, [0, 10, 20, 30, 40]);

    // A camera stale by "100 ms" gets the frame one camera period (83 ms) older, and the
    // sample says so.
    let stale = Mode::Stale {
        camera_s: 0.1,
        lidar_s: 0.0,
        radar_s: 0.0,
    };
    let ds = open(&path, stale, LabelTiming::Keyframes);
    let key = *ds
        .keys()
        .iter()
        .find(|k| k.sweep == 10)
        .expect("keyframe 10");
    let s = ds.sample(key, &mut rng).expect("sample");
    let on_time = t_l20(10) - PHASE;
    let older = frames[frames.iter().position(|&f| f == on_time).unwrap() - 1];
    assert!(
        on_time.abs_diff(older + CAMERA_PERIOD) <= 2,
        "{}",
        on_time - older
    );
    assert_eq!(s.meta.t_c, older);
    assert!((s.meta.staleness.camera_s - (on_time - older) as f64 * 1e-9).abs() < 1e-9);
}
