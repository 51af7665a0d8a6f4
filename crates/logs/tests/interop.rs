//! Interoperability: the log is read by an independent reader, the PyPI `mcap` package with the
//! published `foxglove-schemas-protobuf` classes (scripts/interop/read_log.py).
//!
//! Needs python3 with scripts/interop/requirements.txt installed. Without them the test prints
//! a notice and passes, except under CI (env `CI` set), where it fails.

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use image::{ImageEncoder, Rgb, RgbImage};
use serde_json::{Map, Value, json};
use stalefusion_logs::WriterOptions;
use stalefusion_logs::codec::{LIDAR_FIELDS, LIDAR_STRIDE, RADAR_FIELDS, RADAR_STRIDE};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python() -> Option<&'static str> {
    let probe = "import mcap, foxglove_schemas_protobuf, google.protobuf, numpy, PIL";
    ["python3", "python"].into_iter().find(|py| {
        Command::new(py)
            .args(["-c", probe])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

/// A real JPEG: a colour gradient that differs per frame.
fn real_jpeg(w: u32, h: u32, seed: u32) -> (Vec<u8>, [f64; 3]) {
    let img = RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            (x * 255 / w) as u8,
            (y * 255 / h) as u8,
            ((seed * 40 + x + y) % 256) as u8,
        ])
    });
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 92)
        .write_image(img.as_raw(), w, h, image::ExtendedColorType::Rgb8)
        .unwrap();
    // The mean colour as our own decoder sees it; Pillow's decoder must agree within tolerance.
    let decoded = image::load_from_memory(&jpeg).unwrap().to_rgb8();
    let mut mean = [0.0; 3];
    for p in decoded.pixels() {
        for c in 0..3 {
            mean[c] += p[c] as f64;
        }
    }
    let n = (w * h) as f64;
    (jpeg, mean.map(|m| m / n))
}

fn fields_json(
    spec: &[(
        &str,
        u32,
        foxglove::messages::packed_element_field::NumericType,
    )],
) -> Value {
    spec.iter()
        .map(|(n, o, t)| json!([n, o, t.as_str_name()]))
        .collect()
}

#[test]
fn python_mcap_reader_decodes_the_log() {
    let Some(py) = python() else {
        let msg = "python3 with mcap, foxglove-schemas-protobuf, protobuf, numpy, pillow not found \
                   (pip install -r scripts/interop/requirements.txt)";
        if std::env::var_os("CI").is_some() {
            panic!("{msg}");
        }
        // Written to the real stderr (eprintln! is captured for passing tests) so it shows.
        let _ = writeln!(std::io::stderr(), "NOTICE: interop test skipped: {msg}");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("interop.mcap");
    let mut syn = synthetic();
    let mut means = std::collections::HashMap::new();
    for (k, (_, m)) in syn.messages.iter_mut().enumerate() {
        if let Msg::Camera(f) = m {
            let (jpeg, mean) = real_jpeg(64, 48, k as u32);
            f.jpeg = jpeg;
            means.insert((f.name.clone(), f.t_c), mean);
        }
    }
    syn.write(
        &path,
        WriterOptions {
            chunk_size: 16 << 10,
            ..Default::default()
        },
    );

    // Expectations, from the source data (not from our reader).
    let mut topics = Map::new();
    for t in syn.topics() {
        let schema = match t.as_str() {
            "/tf" => "foxglove.FrameTransform",
            "/labels" => "foxglove.SceneUpdate",
            t if t.ends_with("/image") => "foxglove.CompressedImage",
            t if t.ends_with("/camera_info") => "foxglove.CameraCalibration",
            _ => "foxglove.PointCloud",
        };
        topics.insert(t.clone(), json!({"count": syn.count(&t), "schema": schema}));
    }
    let mut first = Map::new();
    for (log, m) in &syn.messages {
        let topic = m.topic();
        if first.contains_key(&topic) {
            continue;
        }
        let mut e = match m {
            Msg::Lidar(s) => {
                let n = s.points.len();
                let mut pts = Map::new();
                for i in [5, n / 2, n - 1] {
                    let p = &s.points[i];
                    pts.insert(
                        i.to_string(),
                        json!({"x": p.xyz[0], "y": p.xyz[1], "z": p.xyz[2], "intensity": p.intensity,
                               "t": p.t, "ring": p.ring}),
                    );
                }
                json!({"kind": "lidar", "frame_id": format!("lidar_{}", s.name), "num_points": n,
                       "point_stride": LIDAR_STRIDE, "fields": fields_json(&LIDAR_FIELDS), "points": pts})
            }
            Msg::Radar(s) => {
                let n = s.points.len();
                let mut pts = Map::new();
                for i in [0, n - 1] {
                    let p = &s.points[i];
                    pts.insert(
                        i.to_string(),
                        json!({"x": p.xyz[0], "y": p.xyz[1], "z": p.xyz[2], "rcs": p.rcs, "snr": p.snr,
                               "doppler": p.doppler, "doppler_interval": p.doppler_interval, "t": p.t}),
                    );
                }
                json!({"kind": "radar", "frame_id": format!("radar_{}", s.name), "num_points": n,
                       "point_stride": RADAR_STRIDE, "fields": fields_json(&RADAR_FIELDS), "points": pts})
            }
            Msg::Camera(f) => json!({
                "kind": "image", "frame_id": format!("cam_{}", f.name), "width": 64, "height": 48,
                "crc32": crc32fast::hash(&f.jpeg), "mean_rgb": means[&(f.name.clone(), f.t_c)],
                "mean_tolerance": 1.5,
            }),
            Msg::CameraInfo(i) => {
                let c = &i.model;
                json!({"kind": "camera_info", "frame_id": format!("cam_{}", i.name), "width": c.width,
                       "height": c.height, "distortion_model": "plumb_bob", "K": c.k(),
                       "P": [c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0]})
            }
            Msg::Transform(t) => {
                let (v, q) = (t.pose.translation.vector, t.pose.rotation);
                json!({"kind": "tf", "parent": t.parent, "child": t.child,
                       "translation": [v.x, v.y, v.z], "rotation": [q.i, q.j, q.k, q.w]})
            }
            Msg::Labels(l) => {
                let entities: Vec<Value> = l
                    .objects
                    .iter()
                    .map(|o| {
                        let (c, s, v) = (o.box3.center, o.box3.size, o.box3.velocity);
                        json!({"id": o.track_id.to_string(), "frame_id": "world",
                               "metadata": {"class": o.class.name(), "track_id": o.track_id.to_string(),
                                            "vx": v.x.to_string(), "vy": v.y.to_string(), "vz": v.z.to_string()},
                               "position": [c.x, c.y, c.z], "size": [s.x, s.y, s.z]})
                    })
                    .collect();
                json!({"kind": "labels", "entities": entities})
            }
        };
        e["publish_time"] = json!(m.capture_time());
        e["log_time"] = json!(log);
        first.insert(topic, e);
    }
    let mut metadata = Map::new();
    metadata.insert("stalefusion.segment".into(), json!(syn.segment));
    for name in ["front", "back"] {
        metadata.insert(
            format!("stalefusion.camera.{name}"),
            json!({"row_time_s": "0.000025", "exposure_s": "0.008"}),
        );
    }
    let expect =
        json!({"profile": "stalefusion", "topics": topics, "first": first, "metadata": metadata});
    let expect_path = dir.path().join("expect.json");
    std::fs::write(&expect_path, serde_json::to_string_pretty(&expect).unwrap()).unwrap();

    let script = repo_root().join("scripts/interop/read_log.py");
    let out = Command::new(py)
        .arg(&script)
        .arg(&path)
        .arg(&expect_path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "read_log.py failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("OK, 101 messages on 11 topics"), "{stdout}");
}

/// The script itself must notice a mismatch (a test that cannot fail proves nothing).
#[test]
fn python_reader_reports_mismatches() {
    let Some(py) = python() else {
        return; // the test above reports the missing interpreter
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("small.mcap");
    let syn = synthetic();
    syn.write(&path, WriterOptions::default());
    let expect = json!({"profile": "stalefusion",
                        "topics": {"/tf": {"count": 3, "schema": "foxglove.FrameTransform"}},
                        "first": {}, "metadata": {}});
    let expect_path = dir.path().join("expect.json");
    std::fs::write(&expect_path, expect.to_string()).unwrap();
    let script = repo_root().join("scripts/interop/read_log.py");
    let out = Command::new(py)
        .arg(&script)
        .arg(&path)
        .arg(&expect_path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("/tf: 57 messages, expected 3"), "{stderr}");
}

/// The other direction: a log written by the Python converter example (the sketch in
/// docs/log-format.md) is read by `LogReader` with the expected content.
#[test]
fn python_converter_example_writes_a_readable_log() {
    let Some(py) = python() else {
        return; // the first test reports the missing interpreter
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("converted.mcap");
    let script = repo_root().join("scripts/interop/write_example.py");
    let out = Command::new(py).arg(&script).arg(&path).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let r = stalefusion_logs::LogReader::open_strict(&path).unwrap();
    // No stalefusion.index attachment: the reader scans the chunks once.
    assert_eq!(r.index_source(), stalefusion_logs::IndexSource::ChunkScan);
    assert_eq!(r.lidars(), ["top"]);
    assert_eq!(r.cameras(), ["front"]);
    assert_eq!(r.radars(), ["front"]);
    assert_eq!(r.message_count("/tf"), 34);

    let sweep = r
        .lidar_sweep_closest("top", T0 + 190 * MS)
        .unwrap()
        .unwrap();
    assert_eq!(sweep.t_l, T0 + 200 * MS);
    assert_eq!(sweep.points.len(), 100);
    let last = sweep.points[99];
    assert_eq!((last.xyz, last.t, last.ring), ([54.5, 2.0, 0.0], 0.0, 3));

    let info = r.camera_info("front").unwrap().unwrap();
    assert_eq!(
        (info.model.width, info.model.height, info.model.fx),
        (64, 32, 40.0)
    );
    assert_eq!(
        (info.model.row_time_s, info.model.exposure_s),
        (2.5e-5, 0.008)
    );
    let frame = r
        .closest_camera_frame("front", T0 + 80 * MS)
        .unwrap()
        .unwrap();
    assert_eq!(frame.t_c, T0 + 75 * MS);
    let img = image::load_from_memory(&frame.jpeg).unwrap();
    assert_eq!((img.width(), img.height()), (64, 32));

    // The OpenCV camera looks along ego +x.
    let cam = r.extrinsic("cam_front").unwrap();
    let z = cam.rotation * stalefusion_geom::nalgebra::Vector3::z();
    assert!((z - stalefusion_geom::nalgebra::Vector3::x()).norm() < 1e-12);
    let ego = r.ego_track().at(T0 + 300 * MS).unwrap();
    assert!((ego.translation.x - 3.0).abs() < 1e-9);

    let labels = r.labels_closest(T0 + 100 * MS).unwrap().unwrap();
    assert_eq!(labels.objects.len(), 1);
    assert_eq!(labels.objects[0].track_id, 7);
    assert_eq!(labels.objects[0].box3.velocity.x, 8.5);

    // Radar scans at 30, 100, 170 ms with points at t = 0 and -20 ms.
    let pts = r.radar_points_in(&[], T0 + 75 * MS, T0 + 160 * MS).unwrap();
    let times: Vec<u64> = pts.iter().map(|p| (p.t - T0) / MS).collect();
    assert_eq!(times, [100, 80, 150]);
    // Arrival: the camera frame at 75 ms arrives at 135 ms.
    let seen = r.latest_arrived("/cam_front/image", T0 + 134 * MS);
    assert!(seen.is_none());
    assert_eq!(
        r.latest_arrived("/cam_front/image", T0 + 135 * MS)
            .unwrap()
            .publish_time,
        T0 + 75 * MS
    );
}
