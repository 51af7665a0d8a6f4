//! `stalefusion calibrate`: per-class score thresholds chosen on the calibration logs.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use stalefusion_detector::io;
use stalefusion_eval::MatchCriterion;
use stalefusion_geom::Class;
use stalefusion_run::model::ModelSource;
use stalefusion_run::{EvalOptions, EvalSet, evaluate};

use crate::cmd::eval::{Loaded, load_run};

/// Choose a trained model's score threshold per class (Car, Cyc, Ped): the one of the best F1
/// on the calibration logs (`data.calib_every` of the run config: training logs held out of
/// training), synchronized set. The thresholds are stored in the model's `model.json`, so
/// `eval` reports F1 at them and `infer` keeps detections by them; the choice, with F1 and
/// AP on the calibration logs, goes to `calibration.json` beside it. The validation logs are
/// never looked at.
#[derive(clap::Args)]
pub struct Args {
    /// Run config (TOML) of the model: its calibration logs and [eval] defaults.
    #[arg(long)]
    pub config: PathBuf,
    /// The model: a run directory, a model directory or a checkpoint
    /// [default: the run directory of --config].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Match by 2D IoU >= 0.5 instead of the config's criterion.
    #[arg(long)]
    pub iou: bool,
    /// At most this many calibration samples [default: the config's eval.max_samples].
    #[arg(long)]
    pub max_samples: Option<usize>,
    /// Override a config value, as `train --set` (use the same overrides as the training).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = crate::cmd::train::parse_set)]
    pub overrides: Vec<(String, String)>,
}

/// One class's choice.
#[derive(Debug, Serialize)]
struct ClassChoice {
    class: Class,
    /// The stored threshold.
    score_threshold: f32,
    /// F1 on the calibration logs at it; `None` where no detection was right (the default
    /// threshold was kept).
    f1: Option<f64>,
    ap: f64,
    n_gt: usize,
}

/// What `calibration.json` holds.
#[derive(Debug, Serialize)]
struct Calibration {
    criterion: String,
    samples: usize,
    logs: Vec<PathBuf>,
    classes: Vec<ClassChoice>,
}

/// Where the model config that `eval` and `infer` read for `source` lives.
fn config_dir(source: &ModelSource) -> PathBuf {
    match source {
        ModelSource::Model(dir) => dir.clone(),
        ModelSource::Checkpoint { config, .. } => config
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from(".")),
    }
}

/// The training logs recorded in the run directory of `source`, if any.
fn trained_on(source: &ModelSource) -> Result<Vec<PathBuf>> {
    let Some(run) = source.run_dir() else {
        return Ok(Vec::new());
    };
    let path = run.join("logs.json");
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    Ok(v.get("train")
        .and_then(|t| t.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|p| p.as_str().map(PathBuf::from))
                .collect()
        })
        .unwrap_or_default())
}

pub fn run(args: Args) -> Result<()> {
    let Loaded {
        cfg,
        source,
        model,
        mut model_cfg,
        logs,
        device,
        ..
    } = load_run(&args.config, &args.overrides, args.checkpoint.clone())?;
    if logs.calib.is_empty() {
        bail!(
            "{}: no calibration logs; set data.calib_every (e.g. 8) in the run config and \
             train with it, so that thresholds are chosen on logs held out of training, never \
             on the validation logs",
            args.config.display()
        );
    }
    let trained = trained_on(&source)?;
    if let Some(p) = logs.calib.iter().find(|p| trained.contains(p)) {
        bail!(
            "calibration log {} was a training log of this model (its logs.json); train with \
             the same data.calib_every as you calibrate with",
            p.display()
        );
    }
    let opts = EvalOptions {
        sets: vec![EvalSet::parse("synchronized").map_err(anyhow::Error::msg)?],
        criterion: if args.iou {
            MatchCriterion::iou2d()
        } else {
            cfg.eval.criterion
        },
        score_thresholds: [cfg.eval.score_threshold; 3],
        max_samples: args.max_samples.unwrap_or(cfg.eval.max_samples),
        batch_size: cfg.eval.batch_size,
        sample: cfg.data.sample.clone(),
        by_range: false,
    };
    let progress = crate::cmd::eval::bar();
    let report = |_: &str, done: usize, total: usize| {
        progress.set_message("calibration");
        progress.set_length(total as u64);
        progress.set_position(done as u64);
    };
    let results = evaluate(&model, &model_cfg, &logs.calib, &opts, &device, &report)?;
    progress.finish_and_clear();
    let r = results.first().context("no calibration result")?;
    let classes: Vec<ClassChoice> = Class::ALL
        .iter()
        .map(|&c| {
            let m = r.result.class(c);
            let best = r.best_f1[c.index()];
            ClassChoice {
                class: c,
                score_threshold: best.map_or(model_cfg.postprocess.score_threshold, |b| b.0),
                f1: best.map(|b| b.1),
                ap: m.ap,
                n_gt: m.n_gt,
            }
        })
        .collect();
    model_cfg.postprocess.class_score_thresholds =
        classes.iter().map(|c| c.score_threshold).collect();
    let dir = config_dir(&source);
    io::save_config(&model_cfg, &dir)?;
    let calibration = Calibration {
        criterion: opts.criterion.name(),
        samples: r.samples,
        logs: logs.calib.clone(),
        classes,
    };
    let path = dir.join("calibration.json");
    std::fs::write(&path, serde_json::to_string_pretty(&calibration)?)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "score thresholds chosen on {} calibration samples from {} logs ({}):",
        r.samples,
        logs.calib.len(),
        calibration.criterion
    );
    for c in &calibration.classes {
        match c.f1 {
            Some(f1) => println!(
                "  {}: {:.3} (F1 {:.1} %, AP {:.1} %, {} objects)",
                c.class.name(),
                c.score_threshold,
                100.0 * f1,
                100.0 * c.ap,
                c.n_gt
            ),
            None => println!(
                "  {}: {:.3} kept (no true positive among {} objects)",
                c.class.name(),
                c.score_threshold,
                c.n_gt
            ),
        }
    }
    println!(
        "stored in {}; the choice in {}",
        dir.join(io::CONFIG_FILE).display(),
        path.display()
    );
    Ok(())
}
