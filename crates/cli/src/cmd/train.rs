//! `stalefusion train`: train a detector from a run config.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use burn::module::Module;
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_data::Dataset;
use stalefusion_detector::{Detector, InputLayout, io};
use stalefusion_run::model::{FINAL_MODEL_DIR, ModelSource, locate};
use stalefusion_run::sources::Logs;
use stalefusion_run::{DetectorTask, RunConfig, Stage, sources};
use stalefusion_train::{TrainSummary, Trainer};

/// Train a detector. Everything is in the run config (data, sample assembly and augmentation,
/// model preset, optimizer, steps, seed); simulated datasets that do not exist yet are
/// simulated first. Checkpoints go to `<out>/checkpoints/`, one metrics line per logged step
/// to `<out>/metrics.jsonl`, the final model to `<out>/model/`.
#[derive(clap::Args)]
pub struct Args {
    /// Run config (TOML), e.g. configs/train/quickstart.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Output directory [default: out/runs/<name>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue a stopped run from its last checkpoint in --out (same curve as an
    /// uninterrupted run).
    #[arg(long)]
    pub resume: bool,
    /// Stop after this many steps of this invocation, as if killed (resume with --resume).
    #[arg(long)]
    pub stop_after: Option<u64>,
    /// Override a config value: `--set data.sample.mode.p_s=0.05` (TOML values; repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = parse_set)]
    pub overrides: Vec<(String, String)>,
    /// Evaluate the final model on the config's [eval] sets when training is done (after
    /// `calibrate` when the config has calibration logs).
    #[arg(long)]
    pub eval: bool,
}

/// Parses `key=value` of `--set`.
pub fn parse_set(s: &str) -> Result<(String, String), String> {
    let (k, v) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?} is not KEY=VALUE"))?;
    Ok((k.trim().to_string(), v.trim().to_string()))
}

/// The output directory of a run: `--out`, else `out/runs/<name>`.
pub fn run_dir(out: Option<PathBuf>, cfg: &RunConfig) -> PathBuf {
    out.unwrap_or_else(|| PathBuf::from("out/runs").join(cfg.name()))
}

/// A progress bar for simulating missing data.
pub fn simulation_bar() -> ProgressBar {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{spinner} simulating data [{bar:30}] {msg} ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

pub fn run(args: Args) -> Result<()> {
    let cfg = RunConfig::load_with(&args.config, &args.overrides)?;
    let out = run_dir(args.out.clone(), &cfg);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;

    let bar = simulation_bar();
    let logs = sources::resolve(&cfg.data, &|done, total| {
        bar.set_length((total * 10.0) as u64);
        bar.set_position((done * 10.0) as u64);
        bar.set_message(format!("{done:.0}/{total:.0} sim-s"));
    })?;
    bar.finish_and_clear();
    for note in &logs.notes {
        eprintln!("note: {note}");
    }
    let train =
        Dataset::open(&logs.train, cfg.data.sample.clone()).context("opening the training logs")?;
    for line in train.report() {
        eprintln!("note: {line}");
    }
    let first = train
        .sample_at(0, cfg.train.seed, 0)
        .context("assembling a first sample")?;
    let layout = InputLayout::from_sample_config(
        &cfg.data.sample,
        (first.image.width as usize, first.image.height as usize),
    );
    let model_cfg = cfg.model_config()?.resolve(&layout)?;

    let model_json = serde_json::to_string_pretty(&model_cfg)?;
    write_run_files(&out, &cfg, &model_json, &logs)?;

    let mut devices = cfg.training_devices()?.into_iter().map(|d| d.autodiff());
    let device = devices.next().context("no training device")?;
    let replicas: Vec<_> = devices.collect();
    let mut model = model_cfg.init(&device);
    if let Some(source) = cfg.model.init_from.as_ref().filter(|_| !args.resume) {
        model = init_from(model, source, &cfg.model.init_only)?;
    }
    let fingerprint = serde_json::to_string(&(&cfg.data, &model_json))?;
    let samples = train.len();
    let mut task = DetectorTask::new(
        Arc::new(train),
        cfg.loader(),
        &model_cfg,
        cfg.train.optim.backbone_lr_factor,
        device,
        fingerprint,
    )?
    .with_data_parallel(replicas.clone())
    .with_stage(cfg.stage);
    if !replicas.is_empty() {
        eprintln!(
            "data parallel over {} devices: {:?}",
            replicas.len() + 1,
            cfg.devices
        );
    }
    if cfg.stage == Stage::Camera {
        eprintln!(
            "camera pre-training: the image backbone and the dense camera head alone; start a \
             detector from it with [model] init_from = \"{}\", init_only = [\"backbone\", \
             \"dense_camera\"]",
            out.display()
        );
    }
    eprintln!(
        "training {} ({} preset) on {samples} samples from {} logs, {} steps of {} samples \
         ({} batches per epoch); validation: {} logs, calibration: {} logs",
        cfg.name(),
        model_cfg.preset,
        logs.train.len(),
        cfg.train.steps,
        cfg.data.batch_size,
        task.batches_per_epoch(),
        logs.val.len(),
        logs.calib.len()
    );
    let mut trainer = Trainer::new(cfg.train.clone())
        .resume(args.resume)
        .show_progress(true);
    if let Some(n) = args.stop_after {
        trainer = trainer.kill_after(n);
    }
    let output = trainer.run(&mut task, model, &out)?;
    let s = &output.summary;
    if s.end_step >= s.total_steps {
        let dir = out.join(FINAL_MODEL_DIR);
        io::save(&output.model.valid(), &model_cfg, &dir)?;
        println!("{}", finished(s, &dir));
    } else {
        println!(
            "stopped after step {} of {}; continue with --resume",
            s.end_step, s.total_steps
        );
    }
    if task.failed_samples > 0 {
        eprintln!(
            "warning: {} samples failed to assemble and were left out of their batches",
            task.failed_samples
        );
    }
    if args.eval && s.end_step >= s.total_steps {
        if !logs.calib.is_empty() {
            crate::cmd::calibrate::run(crate::cmd::calibrate::Args {
                config: args.config.clone(),
                checkpoint: Some(out.clone()),
                iou: false,
                max_samples: None,
                overrides: args.overrides.clone(),
            })?;
        }
        crate::cmd::eval::run(crate::cmd::eval::Args::for_run(
            args.config.clone(),
            args.overrides.clone(),
            out.clone(),
        ))?;
    }
    Ok(())
}

/// The resolved configs and the log lists, so that calibration, evaluation and inference need
/// only the run directory.
fn write_run_files(out: &Path, cfg: &RunConfig, model_json: &str, logs: &Logs) -> Result<()> {
    let write = |name: &str, text: String| {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write(io::CONFIG_FILE, model_json.to_string())?;
    write("run.toml", toml::to_string(cfg)?)?;
    write(
        "logs.json",
        serde_json::to_string_pretty(&serde_json::json!({
            "train": logs.train, "val": logs.val, "calib": logs.calib
        }))?,
    )
}

/// `[model] init_from`: the tensors of a finished run or model directory loaded into `model`
/// (those of `only` alone when it is not empty), with a report of what was loaded.
fn init_from(model: Detector, source: &Path, only: &[String]) -> Result<Detector> {
    let dir = match locate(source)? {
        ModelSource::Model(dir) => dir,
        ModelSource::Checkpoint { dir, .. } => bail!(
            "model.init_from = {}: a trainer checkpoint ({}); name a finished run or a \
             model directory (model.json + model.bpk)",
            source.display(),
            dir.display()
        ),
    };
    let (loaded, report) = io::init_from(model, &dir, only)?;
    eprintln!(
        "initialized {} tensors from {}; {} kept their initialization{}, {} of it unused",
        report.loaded,
        dir.display(),
        report.kept.len(),
        report
            .kept
            .first()
            .map_or(String::new(), |k| format!(" (e.g. {k})")),
        report.unused.len()
    );
    Ok(loaded)
}

/// The line a finished run prints.
fn finished(s: &TrainSummary, dir: &Path) -> String {
    format!(
        "trained {} steps ({} this time) in {:.1} s, final loss {:.4}; model in {}",
        s.end_step,
        s.end_step - s.start_step,
        s.wall_s,
        s.final_loss.unwrap_or(f64::NAN),
        dir.display()
    )
}
