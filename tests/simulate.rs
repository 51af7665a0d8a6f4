//! End-to-end checks of the `stalefusion` binary on a short simulated segment: determinism,
//! the log's content read back, an independent Python reader, config errors, and the pictures.

mod common;

use common::{ok, run};
use serde_json::{Map, Value, json};
use stalefusion_logs::LogReader;
use stalefusion_logs::types::names;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const DURATION_S: f64 = 1.5;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

struct Sim {
    _dir: tempfile::TempDir,
    config: PathBuf,
    out_a: PathBuf,
    out_b: PathBuf,
}

/// One short segment simulated twice (into two directories), shared by the tests.
fn sim() -> &'static Sim {
    static SIM: OnceLock<Sim> = OnceLock::new();
    SIM.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let config = dir.path().join("short.toml");
        std::fs::write(
            &config,
            format!("seed = 11\nsegments = 1\nduration_s = {DURATION_S}\n[latency]\nprofile = \"busy\"\n"),
        )
        .expect("write config");
        let out_a = dir.path().join("a");
        let out_b = dir.path().join("b");
        for (out, jobs) in [(&out_a, "2"), (&out_b, "1")] {
            ok(&["simulate", "--config", path(&config), "--out", path(out), "--jobs", jobs]);
        }
        Sim { _dir: dir, config, out_a, out_b }
    })
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

fn segment(out: &Path) -> PathBuf {
    out.join("segment_0000.mcap")
}

#[test]
fn same_config_and_seed_give_byte_identical_logs() {
    let s = sim();
    let a = std::fs::read(segment(&s.out_a)).expect("segment a");
    let b = std::fs::read(segment(&s.out_b)).expect("segment b");
    assert!(a.len() > 100_000, "segment is {} bytes", a.len());
    assert!(
        a == b,
        "logs differ although config and seed are the same (different thread counts)"
    );
    // The resolved config is saved with the dataset.
    let resolved = std::fs::read_to_string(s.out_a.join("dataset.toml")).expect("dataset.toml");
    assert!(resolved.contains("seed = 11"), "{resolved}");
}

#[test]
fn simulated_log_has_the_documented_layout() {
    let s = sim();
    let reader = LogReader::open_strict(segment(&s.out_a)).expect("log opens without damage");
    let cameras = reader.cameras();
    let lidars = reader.lidars();
    assert_eq!(cameras.len(), 6, "{cameras:?}");
    assert!(!lidars.is_empty() && reader.radars().len() >= 3);
    let sweeps_expected = (DURATION_S * 10.0).round() as usize;
    for l in &lidars {
        // The busy profile drops a few messages; nothing is duplicated.
        let n = reader.lidar_sweeps(l).len();
        assert!(
            n <= sweeps_expected && n + 2 >= sweeps_expected,
            "{l}: {n} sweeps"
        );
        let sweep = reader
            .lidar_sweep(&reader.lidar_sweeps(l)[0])
            .expect("sweep decodes");
        assert!(
            sweep.points.len() > 5_000,
            "{l}: {} points",
            sweep.points.len()
        );
        let t_max = sweep.points.iter().map(|p| p.t).fold(f32::MIN, f32::max);
        assert_eq!(t_max, 0.0, "sweep time is its last point's time");
        assert!(reader.extrinsic(&names::lidar_frame(l)).is_some());
    }
    for c in &cameras {
        let frames = reader.camera_frames(c);
        assert!(
            frames.len() + 3 >= sweeps_expected && frames.len() <= sweeps_expected,
            "{c}: {}",
            frames.len()
        );
        let info = reader
            .camera_info(c)
            .expect("calibration decodes")
            .expect("calibration present");
        assert_eq!((info.model.width, info.model.height), (384, 192));
        assert!(info.model.row_time_s > 0.0 && info.model.exposure_s > 0.0);
        let frame = reader.camera_frame(&frames[0]).expect("frame decodes");
        let img = image::load_from_memory(&frame.jpeg).expect("JPEG decodes");
        assert_eq!((img.width(), img.height()), (384, 192));
        for e in frames {
            assert!(e.log_time >= e.publish_time, "arrival before capture");
        }
    }
    // Ego poses at 100 Hz over the segment (plus the lead-in).
    let (t0, t1) = reader.ego_track().span().expect("poses");
    let n = reader.ego_track().len();
    assert!(
        ((t1 - t0) as f64 / 1e7 - (n - 1) as f64).abs() < 1.0,
        "poses not at 100 Hz"
    );
    assert!(t1 - t0 >= (DURATION_S * 1e9) as u64);
    // Labels with all three classes possible, world frame, track ids unique per set.
    let labels = reader.labels();
    assert_eq!(labels.len(), sweeps_expected);
    let set = reader.label_set(&labels[0]).expect("labels decode");
    assert!(!set.objects.is_empty());
    let mut ids: Vec<u64> = set.objects.iter().map(|o| o.track_id).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), set.objects.len());
    let meta = reader
        .metadata_named("stalefusion.segment")
        .expect("segment metadata");
    assert_eq!(meta.get("dataset_seed").map(String::as_str), Some("11"));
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

#[test]
fn python_reader_decodes_a_simulated_log() {
    let Some(py) = python() else {
        let msg = "python3 with scripts/interop/requirements.txt not found";
        assert!(std::env::var_os("CI").is_none(), "{msg}");
        eprintln!("NOTICE: simulated-log interop test skipped: {msg}");
        return;
    };
    let s = sim();
    let log = segment(&s.out_a);
    let reader = LogReader::open_strict(&log).expect("log opens");
    // Expectations: topics and counts from the index, first-message content from our decoder;
    // the Python side decodes independently and must agree.
    let mut topics = Map::new();
    for t in reader.topics() {
        topics.insert(
            t.topic.clone(),
            json!({"count": t.message_count, "schema": t.schema}),
        );
    }
    let mut first = Map::new();
    for l in reader.lidars() {
        let e = reader.lidar_sweeps(&l)[0];
        let sweep = reader.lidar_sweep(&e).expect("sweep");
        let n = sweep.points.len();
        let mut pts = Map::new();
        for i in [0, n / 3, n - 1] {
            let p = &sweep.points[i];
            pts.insert(
                i.to_string(),
                json!({"x": p.xyz[0], "y": p.xyz[1], "z": p.xyz[2],
                "intensity": p.intensity, "t": p.t, "ring": p.ring}),
            );
        }
        first.insert(
            names::lidar_topic(&l),
            json!({"kind": "lidar", "frame_id": names::lidar_frame(&l),
            "num_points": n, "point_stride": stalefusion_logs::codec::LIDAR_STRIDE,
            "fields": fields(&stalefusion_logs::codec::LIDAR_FIELDS), "points": pts,
            "publish_time": e.publish_time, "log_time": e.log_time}),
        );
    }
    for c in reader.cameras() {
        let e = reader.camera_frames(&c)[0];
        let frame = reader.camera_frame(&e).expect("frame");
        let img = image::load_from_memory(&frame.jpeg)
            .expect("jpeg")
            .to_rgb8();
        let mut mean = [0.0f64; 3];
        for p in img.pixels() {
            for k in 0..3 {
                mean[k] += p[k] as f64 / (img.width() * img.height()) as f64;
            }
        }
        first.insert(
            names::camera_image_topic(&c),
            json!({"kind": "image",
            "frame_id": names::camera_frame(&c), "width": img.width(), "height": img.height(),
            "crc32": crc32fast::hash(&frame.jpeg), "mean_rgb": mean, "mean_tolerance": 1.5,
            "publish_time": e.publish_time, "log_time": e.log_time}),
        );
    }
    let mut metadata = Map::new();
    for m in reader.metadata() {
        metadata.insert(m.name.clone(), json!(m.map));
    }
    let expect =
        json!({"profile": "stalefusion", "topics": topics, "first": first, "metadata": metadata});
    let expect_path = s.out_a.join("expect.json");
    std::fs::write(&expect_path, serde_json::to_string(&expect).expect("json"))
        .expect("write expect");
    let out = Command::new(py)
        .arg(repo_root().join("scripts/interop/read_log.py"))
        .arg(&log)
        .arg(&expect_path)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "independent reader disagrees:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn fields(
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
fn config_errors_name_the_key_and_the_file() {
    let dir = tempfile::tempdir().expect("temp dir");
    let cases = [
        (
            "seed = 1\n[world]\nblock_sise_m = 80.0\n",
            "world.block_sise_m",
        ),
        ("seed = \"one\"\n", "seed"),
        (
            "seed = 1\n[[rig.cameras]]\nname = \"front\"\nwidth = \"wide\"\n",
            "rig.cameras[0].width",
        ),
        ("segments = 0\n", "segments"),
    ];
    for (i, (text, key)) in cases.iter().enumerate() {
        let cfg = dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&cfg, text).expect("write");
        let out = run(&[
            "simulate",
            "--config",
            path(&cfg),
            "--out",
            path(&dir.path().join("o")),
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "config {i} was accepted");
        assert!(
            err.contains(path(&cfg)),
            "error does not name the file: {err}"
        );
        assert!(err.contains(key), "error does not name `{key}`: {err}");
    }
}

#[test]
fn show_and_profile_write_pictures() {
    let s = sim();
    let log = segment(&s.out_a);
    let dir = tempfile::tempdir().expect("temp dir");
    let cameras = LogReader::open(&log).expect("log").cameras();
    // `show` of the log's first camera at 1.8 s into `out`, with more arguments.
    let show = |out: &std::path::Path, more: &[&str]| {
        let mut args = vec![
            "show",
            "--log",
            path(&log),
            "--time",
            "1.8",
            "--camera",
            &cameras[0],
            "--out",
            path(out),
        ];
        args.extend_from_slice(more);
        ok(&args)
    };
    let png = dir.path().join("show.png");
    let stdout = show(&png, &[]);
    assert!(stdout.contains("points"), "{stdout}");
    let img = image::open(&png).expect("show PNG");
    assert_eq!((img.width(), img.height()), (384, 192));
    let stale = dir.path().join("stale.png");
    let stdout = show(&stale, &["--camera-staleness", "0.1"]);
    assert!(stdout.contains("staleness 100 ms"), "{stdout}");
    let prof = dir.path().join("profile.png");
    ok(&["profile", "--log", path(&log), "--out", path(&prof)]);
    assert!(image::open(&prof).expect("profile PNG").width() > 0);
    // An assembled sample with a stale camera: both conventions side by side, under their
    // captions, or one of them.
    let show_stale = |out: &std::path::Path, more: &[&str]| {
        let mut args = vec!["--mode", "camera-stale-100ms"];
        args.extend_from_slice(more);
        show(out, &args)
    };
    let sample_png = dir.path().join("sample.png");
    let stdout = show_stale(&sample_png, &[]);
    assert!(stdout.contains("staleness camera 100 ms"), "{stdout}");
    assert!(stdout.contains("on-time | capture"), "{stdout}");
    let row = image::open(&sample_png).expect("sample PNG");
    assert_eq!((row.width(), row.height()), (2 * 384 + 8, 28 + 192));
    let one = dir.path().join("one.png");
    show_stale(&one, &["--reference", "capture"]);
    assert_eq!(image::open(&one).expect("sample PNG").width(), 384);
    // A camera that does not exist is a clear error.
    let out = run(&[
        "show",
        "--log",
        path(&log),
        "--time",
        "1.0",
        "--camera",
        "nope",
        "--out",
        path(&png),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope"));
    let _ = &s.config;
}

#[test]
fn dataset_stats_summarize_every_mode() {
    let s = sim();
    let stdout = ok(&[
        "dataset",
        "stats",
        "--logs",
        path(&s.out_a),
        "--max-samples",
        "24",
    ]);
    for mode in [
        "synchronized",
        "camera-stale-100ms",
        "augmented",
        "on-vehicle",
    ] {
        assert!(
            stdout.contains(&format!("== {mode}:")),
            "{mode} missing:\n{stdout}"
        );
    }
    // In the stale-camera set every summarized sample has camera staleness 0.1 s.
    let stale = stdout
        .split("== camera-stale-100ms")
        .nth(1)
        .expect("stale section");
    assert!(
        stale.contains("camera staleness (s): mean 0.100"),
        "{stale}"
    );
    let out = run(&[
        "dataset",
        "stats",
        "--logs",
        path(&s.out_a),
        "--modes",
        "sideways",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown mode"));
}
