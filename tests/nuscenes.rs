//! The real-data path end to end on a stand-in for a nuScenes download: simulated logs
//! written out as a nuScenes dataroot (`stalefusion export nuscenes`), imported back
//! (`stalefusion import nuscenes`, as a user with the real dataset runs it), then the shipped
//! configs/train/nuscenes-small.toml (with the `tiny` model, a few steps and smaller images)
//! trains, evaluates into the table and runs on a log. Shapes, files and ranges, not accuracy.

mod common;

use common::{BIN, ok, p};
use serde_json::Value;
use std::path::Path;
use std::process::Command;

#[test]
fn import_train_and_evaluate_a_nuscenes_dataroot() {
    let dir = tempfile::tempdir().expect("temp dir");
    let sim = dir.path().join("sim.toml");
    std::fs::write(&sim, "seed = 9\nsegments = 3\nduration_s = 2.0\n").expect("write");
    let logs = dir.path().join("sim");
    ok(&["simulate", "--config", p(&sim), "--out", p(&logs)]);
    let root = dir.path().join("nuscenes");
    let out = ok(&["export", "nuscenes", "--logs", p(&logs), "--out", p(&root)]);
    assert!(out.contains("exported 3 scene(s)"), "{out}");
    assert!(root.join("v1.0-mini/sample_annotation.json").is_file());

    let imported = dir.path().join("imported");
    let import = |more: &[&str]| {
        let mut args = vec![
            "import",
            "nuscenes",
            "--dataroot",
            p(&root),
            "--version",
            "v1.0-mini",
            "--out",
            p(&imported),
            "--lidar-counter-clockwise",
            "--lidar-period-s",
            "0.1",
        ];
        args.extend_from_slice(more);
        ok(&args)
    };
    let out = import(&[]);
    assert!(out.contains("imported 3 scene(s)"), "{out}");
    // A rerun resumes: the scenes there are kept.
    let out = import(&["--scenes", "segment_0001"]);
    assert!(out.contains("imported 0 scene(s)"), "{out}");

    let root_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let cfg = root_dir.join("configs/train/nuscenes-small.toml");
    let logs_set = format!("data.logs=[\"{}\"]", p(&imported));
    let sets: Vec<String> = [
        logs_set.as_str(),
        "model.preset=\"tiny\"",
        "model.override.head.num_queries=16",
        "data.sample.image_size=[192, 96]",
        "data.val_every=3",
        "data.calib_every=0",
        "data.batch_size=2",
        "data.workers=1",
        "train.steps=3",
        "train.checkpoint_every=3",
        "train.log_every=1",
        "eval.max_samples=6",
    ]
    .iter()
    .flat_map(|s| ["--set".to_string(), s.to_string()])
    .collect();
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    let run = dir.path().join("run");
    let mut args = vec!["train", "--config", p(&cfg), "--out", p(&run)];
    args.extend_from_slice(&sets);
    ok(&args);
    assert!(run.join("model/model.bpk").is_file());
    // The resampled images set the model's input size.
    let model: Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("model.json")).expect("model.json"))
            .expect("json");
    let text = model.to_string();
    assert!(text.contains("192") && text.contains("96"), "{text}");

    let eval_dir = dir.path().join("eval");
    let mut args = vec![
        "eval",
        "--config",
        p(&cfg),
        "--checkpoint",
        p(&run),
        "--out",
        p(&eval_dir),
    ];
    args.extend_from_slice(&sets);
    let table = ok(&args);
    let records: Value = serde_json::from_str(
        &std::fs::read_to_string(eval_dir.join("metrics.json")).expect("metrics.json"),
    )
    .expect("json");
    let records = records.as_array().expect("records");
    // Five sets of the config, three classes each.
    assert_eq!(records.len(), 5 * 3, "{table}");
    for set in [
        "synchronized",
        "camera-stale-100ms",
        "lidar-stale-100ms",
        "camera-dropout",
    ] {
        assert!(table.contains(set), "{set} missing from\n{table}");
    }
    for r in records {
        let f1 = r["f1"].as_f64().expect("f1");
        assert!((0.0..=1.0).contains(&f1), "{r}");
    }

    // Inference on an imported log: no arrival times, so the synchronized pairs, at the
    // trained image size.
    let dets = dir.path().join("dets.mcap");
    let out = Command::new(BIN)
        .args(["infer", "--checkpoint", p(&run), "--log"])
        .arg(imported.join("segment_0002.mcap"))
        .args(["--out", p(&dets), "--max-frames", "3"])
        .output()
        .expect("infer runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("capture times only"), "{err}");
    assert!(dets.is_file());
}
