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

/// Parses a mode name as the eval sets name them (see `Mode::from_name`).
pub fn parse_mode(name: &str, base: &SampleConfig) -> Result<Mode> {
    Mode::from_name(name, &base.mode).map_err(anyhow::Error::msg)
}

/// The logs of `paths`: files as given, directories as their `.mcap` files (sorted).
pub fn expand(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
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
