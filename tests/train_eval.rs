//! The training, evaluation and inference commands end to end on a tiny simulated dataset:
//! a `tiny` model trains a few steps, is killed and resumed (the resumed run's curve equals
//! an uninterrupted run's), evaluates into the table with every set and class, and runs on a
//! log as on the vehicle. Shapes, files and ranges, not accuracy.

mod common;

use common::{ok, p, run};
use serde_json::Value;
use stalefusion_logs::LogReader;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const SETS: [&str; 9] = [
    "synchronized",
    "camera-stale-100ms",
    "camera-stale-100ms@capture",
    "lidar-stale-100ms",
    "radar-stale-100ms",
    "camera-dropout",
    "on-vehicle",
    "on-vehicle+threshold-150ms",
    "synchronized+drop",
];

/// A JSON result file, parsed.
fn json_file(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `stalefusion eval` of the model in `run` into `out`, with more arguments; its output.
fn eval(cfg: &str, run: &Path, out: &Path, more: &[&str]) -> String {
    let mut args = vec![
        "eval",
        "--config",
        cfg,
        "--checkpoint",
        p(run),
        "--out",
        p(out),
    ];
    args.extend_from_slice(more);
    ok(&args)
}

struct Setup {
    dir: tempfile::TempDir,
    config: PathBuf,
}

/// A run config over three simulated 1.5 s segments (two train, one validates).
fn setup() -> &'static Setup {
    static SETUP: OnceLock<Setup> = OnceLock::new();
    SETUP.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let sim = dir.path().join("sim.toml");
        std::fs::write(
            &sim,
            "seed = 5\nsegments = 3\nduration_s = 1.5\n[latency]\nprofile = \"busy\"\n",
        )
        .expect("write");
        let config = dir.path().join("smoke.toml");
        std::fs::write(
            &config,
            format!(
                r#"name = "smoke"
[data]
val_every = 3
batch_size = 2
workers = 1
[[data.sim]]
config = "{sim}"
dir = "{logs}"
[data.sample.mode]
kind = "augmented"
p_s = 0.5
[model]
preset = "tiny"
[model.override.head]
num_queries = 16
[train]
steps = 6
checkpoint_every = 3
log_every = 1
seed = 3
[train.optim.schedule]
lr = 1e-3
warmup_steps = 2
[eval]
max_samples = 6
"#,
                sim = p(&sim),
                logs = p(&dir.path().join("logs")),
            ),
        )
        .expect("write");
        // Simulated here, once: tests running in parallel must not both simulate on first use.
        ok(&[
            "simulate",
            "--config",
            p(&sim),
            "--out",
            p(&dir.path().join("logs")),
        ]);
        Setup { dir, config }
    })
}

fn losses(run_dir: &Path) -> Vec<(u64, u64)> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| {
            let v: Value = serde_json::from_str(l).expect("json line");
            let loss = v["loss"].as_f64().expect("loss");
            assert!(loss.is_finite() && loss > 0.0, "{l}");
            (v["step"].as_u64().expect("step"), loss.to_bits())
        })
        .collect()
}

#[test]
fn train_resume_eval_and_infer() {
    let s = setup();
    let cfg = p(&s.config);
    // Killed after 4 steps (one checkpoint at 3), then resumed.
    let run_a = s.dir.path().join("run_a");
    let out = ok(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&run_a),
        "--stop-after",
        "4",
    ]);
    assert!(out.contains("--resume"), "{out}");
    assert!(run_a.join("checkpoints").is_dir());
    ok(&["train", "--config", cfg, "--out", p(&run_a), "--resume"]);
    assert!(run_a.join("model/model.bpk").is_file());
    // Uninterrupted.
    let run_b = s.dir.path().join("run_b");
    ok(&["train", "--config", cfg, "--out", p(&run_b)]);
    let (a, b) = (losses(&run_a), losses(&run_b));
    assert_eq!(a.len(), 6);
    assert_eq!(a, b, "a resumed run follows the uninterrupted curve");
    // The training curves: one PNG of four panels side by side.
    let out = ok(&["plot", "--run", p(&run_a), "--smooth", "3"]);
    assert!(out.contains("6 logged steps"), "{out}");
    let curves = image::open(run_a.join("curves.png")).expect("curves.png");
    assert_eq!((curves.width(), curves.height()), (4 * 420, 340));

    // Data parallel over a device list (the CPU device twice) trains and logs every step.
    let run_dp = s.dir.path().join("run_dp");
    let out = run(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&run_dp),
        "--set",
        r#"devices=["flex","flex"]"#,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("data parallel over 2 devices"));
    assert_eq!(losses(&run_dp).len(), 6);

    // A run initialized from another: every tensor taken; a checkpoint is not a model.
    let run_init = s.dir.path().join("run_init");
    let from = format!("model.init_from=\"{}\"", p(&run_a));
    let out = run(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&run_init),
        "--set",
        &from,
        "--set",
        "train.steps=1",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && err.contains("initialized"), "{err}");
    assert!(err.contains("0 kept their initialization"), "{err}");
    let from = format!(
        "model.init_from=\"{}\"",
        p(&run_a.join("checkpoints/step_00000003"))
    );
    let refused = run(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&s.dir.path().join("run_init2")),
        "--set",
        &from,
    ]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("checkpoint"),
        "{err}"
    );

    // Camera pre-training, then a detector that takes its backbone and camera head only.
    let run_cam = s.dir.path().join("run_cam");
    let out = run(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&run_cam),
        "--set",
        r#"stage="camera""#,
        "--set",
        "train.steps=2",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && err.contains("camera pre-training"),
        "{err}"
    );
    let terms: Vec<String> = std::fs::read_to_string(run_cam.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .flat_map(|l| {
            let v: Value = serde_json::from_str(l).expect("json");
            v["terms"]
                .as_object()
                .expect("terms")
                .keys()
                .cloned()
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(
        !terms.is_empty() && terms.iter().all(|t| t.starts_with("dense_cam/")),
        "{terms:?}"
    );
    let from = format!("model.init_from=\"{}\"", p(&run_cam));
    let out = run(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&s.dir.path().join("run_after_cam")),
        "--set",
        &from,
        "--set",
        r#"model.init_only=["backbone","dense_camera"]"#,
        "--set",
        "train.steps=1",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && err.contains("initialized"), "{err}");
    assert!(!err.contains(" 0 kept their initialization"), "{err}");

    // A fresh run into a used directory is refused, naming --resume.
    let refused = run(&["train", "--config", cfg, "--out", p(&run_b)]);
    assert!(!refused.status.success());

    // Evaluation: every set and class, values in range.
    let eval_dir = s.dir.path().join("eval");
    let sets = SETS.join(",");
    let table = eval(cfg, &run_a, &eval_dir, &["--sets", &sets]);
    for set in SETS {
        assert!(table.contains(set), "{set} missing from\n{table}");
    }
    assert!(
        table.contains("Samples per policy branch")
            && table.contains("- on-vehicle+threshold-150ms: "),
        "{table}"
    );
    let records: Value = json_file(&eval_dir.join("metrics.json"));
    let records = records.as_array().expect("an array of records");
    assert_eq!(records.len(), SETS.len() * 3);
    for r in records {
        for key in ["precision", "recall", "f1", "ap"] {
            let v = r[key].as_f64().expect(key);
            assert!((0.0..=1.0).contains(&v), "{key} = {v} in {r}");
        }
        assert!(r["n_gt"].as_u64().is_some());
    }
    assert!(eval_dir.join("table.md").is_file() && eval_dir.join("metrics.csv").is_file());
    // The miss decomposition: per set and class, the causes add up to the table's fn and fp.
    assert!(eval_dir.join("diagnosis.md").is_file());
    let diagnosis: Value = json_file(&eval_dir.join("diagnosis.json"));
    let sum = |pairs: &Value| -> u64 {
        let pairs = pairs.as_array().expect("(cause, count) pairs");
        pairs.iter().map(|p| p[1].as_u64().expect("count")).sum()
    };
    let diagnosis = diagnosis.as_array().expect("(set, diagnosis) pairs");
    assert_eq!(diagnosis.len(), SETS.len());
    for r in records {
        let d = diagnosis
            .iter()
            .find(|d| d[0] == r["set"])
            .unwrap_or_else(|| panic!("no diagnosis of {}", r["set"]));
        let classes = d[1]["classes"].as_array().expect("classes");
        let c = classes
            .iter()
            .find(|c| c["class"] == r["class"])
            .expect("class");
        assert_eq!(sum(&c["misses"]), r["fn"].as_u64().expect("fn"), "{r}");
        assert_eq!(
            sum(&c["false_positives"]),
            r["fp"].as_u64().expect("fp"),
            "{r}"
        );
    }
    // The evaluated frames do not depend on which other sets are listed: the synchronized
    // rows alone equal those of the evaluation of every set.
    let sync_dir = s.dir.path().join("eval-sync");
    eval(cfg, &run_a, &sync_dir, &["--sets", "synchronized"]);
    let alone: Value = json_file(&sync_dir.join("metrics.json"));
    let with_all: Vec<&Value> = records
        .iter()
        .filter(|r| r["set"] == "synchronized")
        .collect();
    let alone: Vec<&Value> = alone.as_array().expect("records").iter().collect();
    assert_eq!(alone, with_all);
    // Synchronized data are fresh: the policy drops nothing, the rows are the same.
    let dropped: Vec<Value> = records
        .iter()
        .filter(|r| r["set"] == "synchronized+drop")
        .map(|r| {
            let mut r = r.clone();
            r["set"] = Value::from("synchronized");
            r
        })
        .collect();
    assert_eq!(dropped.iter().collect::<Vec<_>>(), with_all);
    // Range buckets: rows `synchronized <range>` after the set's own, and every object falls
    // in exactly one bucket.
    let range_dir = s.dir.path().join("eval-range");
    eval(
        cfg,
        &run_a,
        &range_dir,
        &["--sets", "synchronized", "--by-range"],
    );
    let ranged: Value = json_file(&range_dir.join("metrics.json"));
    let ranged = ranged.as_array().expect("records");
    assert_eq!(ranged.len(), 4 * 3);
    assert_eq!(ranged[..3].iter().collect::<Vec<_>>(), with_all);
    for r in &with_all {
        let buckets: Vec<&Value> = ranged[3..]
            .iter()
            .filter(|b| b["class"] == r["class"])
            .collect();
        let names: Vec<&str> = buckets.iter().filter_map(|b| b["set"].as_str()).collect();
        assert_eq!(
            names,
            [
                "synchronized 0-20 m",
                "synchronized 20-40 m",
                "synchronized >40 m"
            ]
        );
        let n_gt: u64 = buckets.iter().filter_map(|b| b["n_gt"].as_u64()).sum();
        assert_eq!(Some(n_gt), r["n_gt"].as_u64(), "{r}");
    }
    // The staleness curve: F1 per class at -200, -100, 0, 100, 200 ms for each modality.
    let curve_dir = s.dir.path().join("curve");
    eval(
        cfg,
        &run_a,
        &curve_dir,
        &[
            "--sets",
            "synchronized",
            "--max-samples",
            "2",
            "--staleness-curve",
            "--curve-step-ms",
            "100",
        ],
    );
    let curve = std::fs::read_to_string(curve_dir.join("staleness_curve.csv")).expect("curve csv");
    assert_eq!(curve.lines().count(), 1 + 3 * 5 * 3, "{curve}");
    assert!(
        curve.contains("camera,-200,Car,") && curve.contains("radar,200,Ped,"),
        "{curve}"
    );
    assert!(curve_dir.join("staleness_curve.png").is_file());
    // A checkpoint directory loads too.
    let step3 = run_a.join("checkpoints/step_00000003");
    ok(&[
        "eval",
        "--config",
        cfg,
        "--checkpoint",
        p(&step3),
        "--out",
        p(&s.dir.path().join("eval3")),
        "--sets",
        "synchronized",
        "--iou",
    ]);

    // Inference on a validation log as on the vehicle.
    let log = s.dir.path().join("logs/segment_0001.mcap");
    let det = s.dir.path().join("det.mcap");
    let png = s.dir.path().join("png");
    let report = ok(&[
        "infer",
        "--checkpoint",
        p(&run_a),
        "--log",
        p(&log),
        "--out",
        p(&det),
        "--max-frames",
        "4",
        "--png-dir",
        p(&png),
    ]);
    assert!(report.contains("latency"), "{report}");
    // The convention the model was trained with, from its run.toml.
    assert!(report.contains("reference convention: on-time"), "{report}");
    let reader = LogReader::open(&det).expect("detections log");
    let topics: Vec<String> = reader.topics().iter().map(|t| t.topic.clone()).collect();
    assert!(
        topics.iter().any(|t| t.ends_with("/detections"))
            && topics.iter().any(|t| t.ends_with("/annotations")),
        "{topics:?}"
    );
    let frames = std::fs::read_to_string(format!("{}.frames.csv", p(&det))).expect("csv");
    assert_eq!(frames.lines().count(), 1 + 4, "{frames}");
    assert!(
        frames.starts_with("t_l_ns,camera,t_c_ns,t_ref_ns,"),
        "{frames}"
    );
    assert_eq!(std::fs::read_dir(&png).expect("png dir").count(), 4);
}

#[test]
fn calibrate_chooses_thresholds_on_held_out_logs_only() {
    let s = setup();
    let cfg = p(&s.config);
    let held_out = ["--set", "data.calib_every=2"];
    // Without calibration logs, or with logs the model trained on, calibration is refused.
    let run_plain = s.dir.path().join("run_plain");
    ok(&[
        "train",
        "--config",
        cfg,
        "--out",
        p(&run_plain),
        "--set",
        "train.steps=2",
    ]);
    let refused = run(&["calibrate", "--config", cfg, "--checkpoint", p(&run_plain)]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("data.calib_every"),
        "{err}"
    );
    let mut args = vec!["calibrate", "--config", cfg, "--checkpoint", p(&run_plain)];
    args.extend_from_slice(&held_out);
    let refused = run(&args);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && err.contains("was a training log"),
        "{err}"
    );

    // Trained with segment 1 held out, `train --eval` calibrates on it, then evaluates.
    let run_c = s.dir.path().join("run_calib");
    let mut args = vec!["train", "--config", cfg, "--out", p(&run_c), "--eval"];
    args.extend_from_slice(&held_out);
    args.extend_from_slice(&[
        "--set",
        "train.steps=2",
        "--set",
        r#"eval.sets=["synchronized"]"#,
    ]);
    let out = ok(&args);
    assert!(out.contains("score thresholds chosen on"), "{out}");
    let logs = json_file(&run_c.join("logs.json"));
    assert_eq!(logs["calib"].as_array().map(Vec::len), Some(1), "{logs}");
    assert_eq!(logs["train"].as_array().map(Vec::len), Some(1), "{logs}");
    let calib = logs["calib"][0].as_str().expect("path");
    assert!(calib.ends_with("segment_0001.mcap"), "{calib}");
    let model = json_file(&run_c.join("model/model.json"));
    let stored: Vec<f64> = model["postprocess"]["class_score_thresholds"]
        .as_array()
        .expect("thresholds")
        .iter()
        .map(|t| t.as_f64().expect("number"))
        .collect();
    assert_eq!(stored.len(), 3);
    let choice = json_file(&run_c.join("model/calibration.json"));
    assert_eq!(choice["logs"][0].as_str(), Some(calib));
    // The evaluation reports F1 at the stored threshold of each class.
    let records = json_file(&run_c.join("eval/metrics.json"));
    for r in records.as_array().expect("records") {
        let k = ["Car", "Cyc", "Ped"]
            .iter()
            .position(|c| r["class"] == *c)
            .expect("class");
        let t = r["score_threshold"].as_f64().expect("threshold");
        assert!((t - stored[k]).abs() < 1e-6, "{r} vs {stored:?}");
    }
}

#[test]
fn run_config_errors_name_the_key_and_the_file() {
    let s = setup();
    let bad = s.dir.path().join("bad.toml");
    let text = std::fs::read_to_string(&s.config)
        .expect("read")
        .replace("batch_size", "batchsize");
    std::fs::write(&bad, text).expect("write");
    let out = run(&[
        "train",
        "--config",
        p(&bad),
        "--out",
        p(&s.dir.path().join("bad")),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("batchsize") && err.contains("bad.toml"),
        "{err}"
    );
}

/// A fake run directory trained with `p_s` and `seed` whose evaluation has the given F1 per
/// class (Car, Cyc, Ped) on the synchronized set.
fn fake_run(
    root: &Path,
    name: &str,
    (p_s, seed): (f64, u64),
    f1: [f64; 3],
    n_gt: [usize; 3],
) -> PathBuf {
    use stalefusion_eval::{EvalRecord, write_json};
    use stalefusion_geom::Class;
    let dir = root.join(name);
    std::fs::create_dir_all(dir.join("eval")).expect("dir");
    let mode = if p_s == 0.0 {
        "kind = \"synchronized\"".to_string()
    } else {
        format!("kind = \"augmented\"\np_s = {p_s}")
    };
    std::fs::write(
        dir.join("run.toml"),
        format!(
            "name = \"{name}\"\n[data]\nlogs = [\"x\"]\n[data.sample.mode]\n{mode}\n[model]\npreset = \"tiny\"\n[train]\nsteps = 1\nseed = {seed}\n"
        ),
    )
    .expect("write");
    let records: Vec<EvalRecord> = Class::ALL
        .iter()
        .zip(f1.into_iter().zip(n_gt))
        .map(|(&class, (f1, n_gt))| EvalRecord {
            set: "synchronized".into(),
            model: name.into(),
            class,
            precision: f1,
            recall: f1,
            f1,
            ap: f1,
            tp: 1,
            fp: 0,
            r#fn: 0,
            n_gt,
            score_threshold: 0.3,
            criterion: "test".into(),
            f1_lo: (n_gt > 0).then_some(f1 - 0.05),
            f1_hi: (n_gt > 0).then_some(f1 + 0.05),
        })
        .collect();
    write_json(&dir.join("eval/metrics.json"), &records).expect("json");
    dir
}

#[test]
fn sweep_report_normalizes_f1_by_the_mean_of_the_p_s_zero_runs() {
    let dir = tempfile::tempdir().expect("temp dir");
    let a = fake_run(dir.path(), "ps-0", (0.0, 1), [0.5, 0.4, 0.1], [9, 3, 4]);
    // The second seed of P_S = 0: the baseline is the mean of both (Ped 0.2).
    let a2 = fake_run(dir.path(), "ps-0-s2", (0.0, 2), [0.5, 0.4, 0.3], [9, 3, 4]);
    let b = fake_run(dir.path(), "ps-0.1", (0.1, 1), [0.55, 0.4, 0.3], [9, 3, 4]);
    // A run whose frames hold no cyclist: its Cyc F1 is absent, not 0.
    let c = fake_run(dir.path(), "ps-0.2", (0.2, 1), [0.45, 0.0, 0.2], [9, 0, 4]);
    let out = dir.path().join("sweep");
    ok(&[
        "sweep-report",
        "--runs",
        p(&b),
        p(&a),
        p(&c),
        p(&a2),
        "--sets",
        "synchronized",
        "--out",
        p(&out),
    ]);
    let csv = std::fs::read_to_string(out.join("ps_sweep.csv")).expect("csv");
    // Car 0.55 / 0.5, Cyc 0.4 / 0.4, Ped 0.3 / mean(0.1, 0.3).
    for (class, norm) in [("Car", 1.1), ("Cyc", 1.0), ("Ped", 1.5)] {
        let line = csv
            .lines()
            .find(|l| l.starts_with(&format!("0.1,1,synchronized,{class},")))
            .expect("row");
        let v: f64 = line
            .rsplit(',')
            .next()
            .expect("value")
            .parse()
            .expect("number");
        assert!((v - norm).abs() < 1e-9, "{line}");
    }
    let md = std::fs::read_to_string(out.join("ps_sweep.md")).expect("md");
    let row = md
        .lines()
        .find(|l| l.starts_with("| 0.2 | 1 |"))
        .expect("P_S = 0.2 row");
    assert!(row.contains("| 0.900 | - | - |"), "{row}");
    assert!(out.join("ps_sweep.png").is_file());
    // The combined table of both runs.
    let table = ok(&[
        "table",
        "--metrics",
        p(&a.join("eval/metrics.json")),
        p(&b.join("eval/metrics.json")),
        "--rows",
        "synchronized:ps-0,synchronized:ps-0.1",
        "--intervals",
    ]);
    assert!(
        table.contains("ps-0.1") && table.contains("55.0%"),
        "{table}"
    );
    assert!(
        table.contains("| synchronized | ps-0.1 | 40.0% (35.0-45.0) | 55.0% (50.0-60.0) |"),
        "{table}"
    );
    assert!(md.contains("0.550 (0.500-0.600)"), "{md}");
}
