//! `stalefusion eval`: the paper's table for a trained model on named validation sets.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_eval::{
    EvalRecord, MatchCriterion, markdown_diagnosis, markdown_f1_intervals, markdown_table,
    write_csv, write_json,
};
use stalefusion_geom::Class;
use stalefusion_run::model::{ModelSource, device, load, locate};
use stalefusion_run::{EvalOptions, EvalSet, RunConfig, SetResult, curve, evaluate, sources};
use stalefusion_viz::curves::{LinePanel, Series, save_line_panels};

use crate::cmd::train::{run_dir, simulation_bar};

/// Evaluate a trained model: precision, recall and F1 per class (Cyc, Car, Ped) on each
/// validation set, printed as the paper's table and written to `<out>/table.md`,
/// `<out>/metrics.csv` and `<out>/metrics.json`; where the misses and false positives come
/// from (depth, lateral, class, score, duplicates, ...) and recall per range go to
/// `<out>/diagnosis.md` and `.json`.
///
/// Sets: synchronized, camera-stale-<ms>ms, lidar-stale-<ms>ms, radar-stale-<ms>ms,
/// camera-dropout (synchronized data, camera dropped at inference), lidar-dropout,
/// radar-dropout, camera-only (LiDAR and radar dropped), on-vehicle (what had arrived at the
/// decision time). A set name may end in @on-time or @capture to assemble it under that
/// reference convention (default: the config's data.sample.reference; docs/data.md), e.g.
/// camera-stale-100ms@capture. A set name may also carry a policy for stale data applied to
/// each sample before the convention, +consume, +drop, +drop-camera (a late image dropped,
/// a late sweep consumed; also drop-lidar, drop-radar) or +threshold-<ms>ms (the paper's
/// on-vehicle recommendation: on-vehicle+threshold-150ms); the table then lists how many
/// samples took each branch. The matching rule is in docs/evaluation.md.
#[derive(clap::Args)]
pub struct Args {
    /// Run config (TOML) of the model: its validation logs and [eval] defaults.
    #[arg(long)]
    config: PathBuf,
    /// The model: a run directory, a model directory or a checkpoint
    /// [default: the run directory of --config].
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Output directory [default: <run directory>/eval].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Sets to evaluate, comma separated [default: the config's eval.sets].
    #[arg(long, value_delimiter = ',')]
    sets: Option<Vec<String>>,
    /// Match by 2D IoU >= 0.5 instead of the BEV centre distance.
    #[arg(long)]
    iou: bool,
    /// Also evaluate each range bucket (0-20, 20-40, > 40 m) on its own: extra rows
    /// `<set> <range>` (objects by their true distance, detections by their predicted one).
    #[arg(long)]
    by_range: bool,
    /// Score threshold of precision, recall and F1, for all classes [default: the model's
    /// calibrated per-class thresholds (`stalefusion calibrate`), else the config's].
    #[arg(long)]
    score_threshold: Option<f32>,
    /// At most this many samples per set [default: the config's].
    #[arg(long)]
    max_samples: Option<usize>,
    /// The model's name in the table [default: the config's name].
    #[arg(long)]
    model_name: Option<String>,
    /// Also sweep camera, LiDAR and radar staleness from -200 ms to +200 ms and write F1
    /// per class as `<out>/staleness_curve.csv` and `.png`.
    #[arg(long)]
    staleness_curve: bool,
    /// Staleness step of the curve, ms.
    #[arg(long, default_value_t = 50)]
    curve_step_ms: u32,
    /// The modalities the curve sweeps, comma separated (under the `capture` convention only
    /// the camera's differs from `on-time`: a stale sweep or radar buffer is compensated to
    /// the on-time T_C under both).
    #[arg(long, value_delimiter = ',', default_value = "camera,lidar,radar")]
    curve_modalities: Vec<String>,
    /// Override a config value, as `train --set` (use the same overrides as the training).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = crate::cmd::train::parse_set)]
    overrides: Vec<(String, String)>,
}

impl Args {
    /// The defaults for the run in `run_dir` trained from `config`.
    pub fn for_run(config: PathBuf, overrides: Vec<(String, String)>, run_dir: PathBuf) -> Self {
        Self {
            config,
            checkpoint: Some(run_dir),
            out: None,
            sets: None,
            iou: false,
            by_range: false,
            score_threshold: None,
            max_samples: None,
            model_name: None,
            staleness_curve: false,
            curve_step_ms: 50,
            curve_modalities: curve::CURVE_MODALITIES.map(String::from).to_vec(),
            overrides,
        }
    }
}

pub fn bar() -> ProgressBar {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{spinner} {msg} [{bar:30}] {pos}/{len} samples, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// The records of set results for model `name`.
pub fn records(results: &[SetResult], name: &str) -> Vec<EvalRecord> {
    results
        .iter()
        .flat_map(|r| {
            let ranges = r
                .by_range
                .iter()
                .flat_map(|(range, res)| res.records(&format!("{} {range}", r.set), name));
            r.result.records(&r.set, name).into_iter().chain(ranges)
        })
        .collect()
}

/// A trained model with the config and logs of its run.
pub struct Loaded {
    /// The run config (with the overrides).
    pub cfg: RunConfig,
    /// The `--checkpoint` (or the run directory of the config).
    pub checkpoint: PathBuf,
    /// What the checkpoint is.
    pub source: ModelSource,
    /// The model.
    pub model: stalefusion_detector::Detector,
    /// Its config.
    pub model_cfg: stalefusion_detector::DetectorConfig,
    /// The run's logs, split.
    pub logs: sources::Logs,
    /// The plain device it runs on.
    pub device: burn::prelude::Device,
}

/// Loads the model at `checkpoint` (default: the run directory of `config`) and resolves the
/// logs of `config` (simulating what is missing).
pub fn load_run(
    config: &Path,
    overrides: &[(String, String)],
    checkpoint: Option<PathBuf>,
) -> Result<Loaded> {
    let cfg = RunConfig::load_with(config, overrides)?;
    let checkpoint = checkpoint.unwrap_or_else(|| run_dir(None, &cfg));
    let source = locate(&checkpoint)?;
    let device = device(&cfg.device)?;
    let (model, model_cfg) = load(&checkpoint, &device)
        .with_context(|| format!("loading the model from {}", checkpoint.display()))?;
    let sim_bar = simulation_bar();
    let logs = sources::resolve(&cfg.data, &|done, total| {
        sim_bar.set_length((total * 10.0) as u64);
        sim_bar.set_position((done * 10.0) as u64);
    })?;
    sim_bar.finish_and_clear();
    Ok(Loaded {
        cfg,
        checkpoint,
        source,
        model,
        model_cfg,
        logs,
        device,
    })
}

/// The thresholds of precision, recall and F1 per class: `--score-threshold` for all, else
/// the model's calibrated ones (`stalefusion calibrate`), else the config's
/// `eval.score_threshold`.
pub fn thresholds(
    flag: Option<f32>,
    model_cfg: &stalefusion_detector::DetectorConfig,
    cfg: &RunConfig,
) -> [f32; 3] {
    if let Some(t) = flag {
        return [t; 3];
    }
    let calibrated = &model_cfg.postprocess.class_score_thresholds;
    Class::ALL.map(|c| {
        calibrated
            .get(c.index())
            .copied()
            .unwrap_or(cfg.eval.score_threshold)
    })
}

pub fn run(args: Args) -> Result<()> {
    // A wrong curve modality fails before the evaluation, not after it.
    curve_modalities(&args)?;
    let loaded = load_run(&args.config, &args.overrides, args.checkpoint.clone())?;
    let out = args.out.clone().unwrap_or_else(|| {
        let run = loaded.source.run_dir();
        run.unwrap_or_else(|| loaded.checkpoint.clone())
            .join("eval")
    });
    let Loaded {
        cfg,
        model,
        model_cfg,
        logs,
        device,
        ..
    } = loaded;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let names = args.sets.clone().unwrap_or_else(|| cfg.eval.sets.clone());
    let sets = names
        .iter()
        .map(|n| EvalSet::parse(n).map_err(anyhow::Error::msg))
        .collect::<Result<Vec<_>>>()?;
    if sets.is_empty() {
        bail!("no evaluation sets");
    }
    let opts = EvalOptions {
        sets,
        criterion: if args.iou {
            MatchCriterion::iou2d()
        } else {
            cfg.eval.criterion
        },
        score_thresholds: thresholds(args.score_threshold, &model_cfg, &cfg),
        max_samples: args.max_samples.unwrap_or(cfg.eval.max_samples),
        batch_size: cfg.eval.batch_size,
        // Evaluation sets are never augmented: their modes replace the training mode.
        sample: cfg.data.sample.clone(),
        by_range: args.by_range,
    };
    let name = args
        .model_name
        .clone()
        .unwrap_or_else(|| cfg.name().to_string());
    let progress = bar();
    let report = |set: &str, done: usize, total: usize| {
        progress.set_message(set.to_string());
        progress.set_length(total as u64);
        progress.set_position(done as u64);
    };
    let results = evaluate(&model, &model_cfg, &logs.val, &opts, &device, &report)?;
    progress.finish_and_clear();
    for r in &results {
        if r.failed > 0 {
            eprintln!(
                "warning: set {}: {} samples failed to assemble",
                r.set, r.failed
            );
        }
        if r.unassembled > 0 {
            eprintln!(
                "note: set {}: {} of the selected frames cannot be assembled in its mode \
                 (log edges), left out",
                r.set, r.unassembled
            );
        }
    }
    let recs = records(&results, &name);
    // What each policy set did with its samples, how old the data it consumed were and how
    // long the detector took.
    let policy_sets: Vec<&SetResult> = results.iter().filter(|r| !r.branches.is_empty()).collect();
    let policy_lines: String = policy_sets
        .iter()
        .map(|r| {
            let counts: Vec<String> = r.branches.iter().map(|(b, n)| format!("{b} {n}")).collect();
            let age = latency(r);
            format!(
                "- {}: {}; data consumed {:.0} ms old on average, 95 % within {:.0} ms, at \
                 most {:.0} ms; detector {:.1} ms per frame (batch {})\n",
                r.set,
                counts.join(", "),
                age.mean_ms,
                age.p95_ms,
                age.max_ms,
                age.detect_ms,
                opts.batch_size
            )
        })
        .collect();
    // The paper's table, then F1 with its bootstrap interval over the evaluated frames.
    let mut table = format!(
        "{}\nF1 with its 95% bootstrap interval over the evaluated frames:\n\n{}",
        markdown_table(&recs),
        markdown_f1_intervals(&recs)
    );
    if !policy_lines.is_empty() {
        table.push_str(&format!("\nSamples per policy branch:\n\n{policy_lines}"));
    }
    println!("{table}");
    std::fs::write(out.join("table.md"), &table)
        .with_context(|| format!("writing {}", out.join("table.md").display()))?;
    write_csv(&out.join("metrics.csv"), &recs)?;
    write_json(&out.join("metrics.json"), &recs)?;
    if !policy_sets.is_empty() {
        let rows: Vec<serde_json::Value> = policy_sets
            .iter()
            .map(|r| {
                let age = latency(r);
                serde_json::json!({
                    "set": r.set,
                    "model": name,
                    "branches": r.branches.iter().cloned().collect::<std::collections::BTreeMap<_, _>>(),
                    "consumed_staleness_ms": {"mean": age.mean_ms, "p95": age.p95_ms, "max": age.max_ms},
                    "detect_ms_per_frame": age.detect_ms,
                    "batch_size": opts.batch_size,
                })
            })
            .collect();
        let path = out.join("policies.json");
        let json = serde_json::to_string_pretty(&rows).context("policies as JSON")?;
        std::fs::write(&path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    let diagnoses: Vec<(String, stalefusion_eval::Diagnosis)> = results
        .iter()
        .map(|r| (r.set.clone(), r.diagnosis.clone()))
        .collect();
    let diagnosis = format!(
        "# Where the misses and false positives of {name} come from\n\n\
         The causes and their order are defined in docs/evaluation.md.\n\n{}",
        markdown_diagnosis(&diagnoses)
    );
    std::fs::write(out.join("diagnosis.md"), diagnosis)
        .with_context(|| format!("writing {}", out.join("diagnosis.md").display()))?;
    let json = serde_json::to_string_pretty(&diagnoses).context("diagnosis as JSON")?;
    std::fs::write(out.join("diagnosis.json"), json)
        .with_context(|| format!("writing {}", out.join("diagnosis.json").display()))?;
    println!(
        "{} samples per set at most, {} frames in all; written to {}",
        opts.max_samples,
        results.iter().map(|r| r.samples).sum::<usize>(),
        out.display()
    );

    if args.staleness_curve {
        staleness_curve(
            &args, &model, &model_cfg, &logs.val, &opts, &device, &out, &name,
        )?;
    }
    Ok(())
}

/// How old the data a set consumed were and the detector's time per frame, ms.
struct Latency {
    mean_ms: f64,
    p95_ms: f64,
    max_ms: f64,
    detect_ms: f64,
}

fn latency(r: &SetResult) -> Latency {
    let mut ages: Vec<f64> = r.consumed_staleness_s.iter().map(|s| s * 1e3).collect();
    ages.sort_by(f64::total_cmp);
    let n = ages.len();
    let at = |q: f64| {
        if n == 0 {
            f64::NAN
        } else {
            ages[((q * n as f64).ceil() as usize).clamp(1, n) - 1]
        }
    };
    Latency {
        mean_ms: if n == 0 {
            f64::NAN
        } else {
            ages.iter().sum::<f64>() / n as f64
        },
        p95_ms: at(0.95),
        max_ms: at(1.0),
        detect_ms: r.detect_s * 1e3 / r.samples.max(1) as f64,
    }
}

/// The modalities of `--curve-modalities`.
fn curve_modalities(args: &Args) -> Result<Vec<&'static str>> {
    args.curve_modalities
        .iter()
        .map(|m| {
            curve::CURVE_MODALITIES
                .into_iter()
                .find(|c| c == m)
                .with_context(|| {
                    format!("--curve-modalities: unknown modality {m:?} (camera, lidar or radar)")
                })
        })
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn staleness_curve(
    args: &Args,
    model: &stalefusion_detector::Detector,
    model_cfg: &stalefusion_detector::DetectorConfig,
    val: &[PathBuf],
    base: &EvalOptions,
    device: &burn::prelude::Device,
    out: &Path,
    name: &str,
) -> Result<()> {
    let modalities = curve_modalities(args)?;
    let progress = bar();
    let report = |set: &str, done: usize, total: usize| {
        progress.set_message(format!("staleness curve: {set}"));
        progress.set_length(total as u64);
        progress.set_position(done as u64);
    };
    let points = curve::staleness_curve(
        model,
        model_cfg,
        val,
        base,
        &curve::CurveSpec {
            step_ms: args.curve_step_ms,
            modalities: modalities.clone(),
        },
        device,
        &report,
    )?;
    progress.finish_and_clear();
    let panels: Vec<LinePanel> = modalities
        .iter()
        .map(|&modality| {
            let mine: Vec<&curve::CurvePoint> =
                points.iter().filter(|p| p.modality == modality).collect();
            let series = Class::ALL
                .iter()
                .map(|&class| Series {
                    name: class.name().to_string(),
                    points: mine
                        .iter()
                        .map(|p| (p.staleness_ms as f64, p.result.class(class).f1))
                        .collect(),
                    error_bars: mine
                        .iter()
                        .map(|p| {
                            let [lo, hi] =
                                p.result.class(class).f1_interval.unwrap_or([f64::NAN; 2]);
                            (p.staleness_ms as f64, lo, hi)
                        })
                        .collect(),
                })
                .collect();
            LinePanel {
                title: format!("{name}: {modality} staleness"),
                x_label: format!("{modality} staleness (ms)"),
                y_label: "F1".into(),
                series,
                reference_y: None,
            }
        })
        .collect();
    let csv_path = out.join("staleness_curve.csv");
    std::fs::write(&csv_path, curve::curve_csv(&points))
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let png = out.join("staleness_curve.png");
    save_line_panels(&panels, &png)?;
    println!(
        "staleness curve: {} and {}",
        csv_path.display(),
        png.display()
    );
    Ok(())
}
