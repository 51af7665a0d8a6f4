//! `stalefusion dataset`: look at assembled samples before training on them.

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_data::{Dataset, Mode, SampleConfig, Stats};
use std::path::PathBuf;

/// Dataset tools.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Samples and objects per class, points per sample, and the staleness of every modality,
    /// for each assembly mode.
    Stats(StatsArgs),
}

/// Assemble samples from logs in each mode and summarize them.
#[derive(clap::Args)]
pub struct StatsArgs {
    /// Log files or directories of logs (.mcap), e.g. out/sim/default.
    #[arg(long, required = true, num_args = 1..)]
    logs: Vec<PathBuf>,
    /// Sample assembly config (TOML; its `mode` is replaced by each of --modes). Defaults
    /// otherwise.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Modes to summarize: synchronized, camera-stale-<ms>ms, lidar-stale-<ms>ms,
    /// radar-stale-<ms>ms, augmented, on-vehicle.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "synchronized,camera-stale-100ms,augmented,on-vehicle"
    )]
    modes: Vec<String>,
    /// At most this many samples per mode, evenly spread over the dataset.
    #[arg(long, default_value_t = 400)]
    max_samples: usize,
    /// Seed of the augmentation draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: Args) -> Result<()> {
    match args.command {
        Command::Stats(a) => stats(a),
    }
}

/// Parses a mode name as the eval sets name them.
pub fn parse_mode(name: &str, base: &SampleConfig) -> Result<Mode> {
    let stale_ms = |prefix: &str| -> Option<Result<f64>> {
        let ms = name.strip_prefix(prefix)?.strip_suffix("ms")?;
        Some(
            ms.parse::<f64>()
                .map(|v| v / 1000.0)
                .with_context(|| format!("mode {name:?}: {ms:?} is not a number of milliseconds")),
        )
    };
    if let Some(s) = stale_ms("camera-stale-") {
        return Ok(Mode::Stale {
            camera_s: s?,
            lidar_s: 0.0,
            radar_s: 0.0,
        });
    }
    if let Some(s) = stale_ms("lidar-stale-") {
        return Ok(Mode::Stale {
            camera_s: 0.0,
            lidar_s: s?,
            radar_s: 0.0,
        });
    }
    if let Some(s) = stale_ms("radar-stale-") {
        return Ok(Mode::Stale {
            camera_s: 0.0,
            lidar_s: 0.0,
            radar_s: s?,
        });
    }
    match name {
        "synchronized" => Ok(Mode::Synchronized),
        "augmented" => Ok(match base.mode {
            Mode::Augmented { .. } => base.mode,
            _ => Mode::Augmented {
                p_s: 0.5,
                t_j: 0.1,
                radar_jitter: true,
            },
        }),
        "on-vehicle" => Ok(match base.mode {
            Mode::OnVehicle { .. } => base.mode,
            _ => Mode::OnVehicle { budget_s: 0.08 },
        }),
        other => bail!(
            "unknown mode {other:?}: expected synchronized, camera-stale-<ms>ms, lidar-stale-<ms>ms, \
             radar-stale-<ms>ms, augmented or on-vehicle"
        ),
    }
}

fn expand(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut logs = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "mcap"))
                .collect();
            found.sort();
            if found.is_empty() {
                bail!("{}: no .mcap logs in this directory", p.display());
            }
            logs.extend(found);
        } else {
            logs.push(p.clone());
        }
    }
    Ok(logs)
}

fn stats(args: StatsArgs) -> Result<()> {
    let base = match &args.config {
        Some(p) => SampleConfig::load(p)?,
        None => SampleConfig::default(),
    };
    let logs = expand(&args.logs)?;
    for name in &args.modes {
        let mut cfg = base.clone();
        cfg.mode = parse_mode(name, &base)?;
        let dataset =
            Dataset::open(&logs, cfg).with_context(|| format!("assembling mode {name}"))?;
        for line in dataset.report() {
            eprintln!("note: {line}");
        }
        let n = dataset.len();
        let take = n.min(args.max_samples.max(1));
        let bar = ProgressBar::new(take as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} {msg} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_message(name.clone());
        let mut stats = Stats::default();
        let mut failed = 0usize;
        for k in 0..take {
            // Evenly spread over the dataset, so a subset still covers every log.
            let index = k * n / take;
            match dataset.sample_at(index, args.seed, 0) {
                Ok(s) => stats.add(&s),
                Err(e) => {
                    failed += 1;
                    bar.suspend(|| eprintln!("warning: sample {index}: {e}"));
                }
            }
            bar.inc(1);
        }
        bar.finish_and_clear();
        println!(
            "== {name}: {n} samples in {} log(s), {take} summarized, {failed} failed",
            logs.len()
        );
        println!("{stats}\n");
    }
    Ok(())
}
