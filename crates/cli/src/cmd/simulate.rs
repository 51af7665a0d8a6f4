//! `stalefusion simulate`: write a simulated dataset.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::segment::{segment_file_name, simulate_segment};
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::Instant;

/// Simulate a dataset: `<out>/segment_NNNN.mcap` for each segment, plus `<out>/dataset.toml`
/// (the resolved config). Segments that already exist are kept (the command resumes); use
/// `--force` to rewrite them.
#[derive(clap::Args)]
pub struct Args {
    /// Simulator config (TOML), e.g. configs/sim/default.toml.
    #[arg(long)]
    config: PathBuf,
    /// Output directory.
    #[arg(long, required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// Override the number of segments in the config.
    #[arg(long)]
    segments: Option<usize>,
    /// Override the segment length in seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Override the master seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Rewrite segments that already exist.
    #[arg(long)]
    force: bool,
    /// Print the resolved config (every default filled in) and exit.
    #[arg(long)]
    print_config: bool,
}

pub fn run(args: Args) -> Result<()> {
    let mut cfg = SimConfig::load(&args.config)?;
    if let Some(n) = args.segments {
        cfg.segments = n;
    }
    if let Some(d) = args.duration {
        cfg.duration_s = d;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    cfg.validate()
        .map_err(|m| anyhow::anyhow!("invalid settings: {m}"))?;
    if args.print_config {
        print!(
            "{}",
            toml::to_string(&cfg).context("serializing the resolved config")?
        );
        return Ok(());
    }
    let out = args.out.clone().context("--out is required")?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let resolved = toml::to_string(&cfg).context("serializing the resolved config")?;
    let dataset_toml = out.join("dataset.toml");
    // Kept segments must come from the same config, or the dataset would mix two; only the
    // number of segments may change (a dataset can grow).
    let same_but_count = |previous: &str| {
        stalefusion_config::from_str::<SimConfig>(previous, &dataset_toml).is_ok_and(|p| {
            SimConfig {
                segments: cfg.segments,
                ..p
            } == cfg
        })
    };
    if !args.force
        && let Ok(previous) = std::fs::read_to_string(&dataset_toml)
        && !same_but_count(&previous)
    {
        anyhow::bail!(
            "{} holds a dataset simulated with a different config ({}); use another --out, or \
             --force to simulate every segment again",
            out.display(),
            dataset_toml.display()
        );
    }
    std::fs::write(&dataset_toml, resolved)
        .with_context(|| format!("writing {}", dataset_toml.display()))?;

    let todo: Vec<usize> = (0..cfg.segments)
        .filter(|&i| args.force || !out.join(segment_file_name(i)).exists())
        .collect();
    let skipped = cfg.segments - todo.len();
    if skipped > 0 {
        eprintln!(
            "{skipped} segment(s) already present in {}, kept (use --force to redo)",
            out.display()
        );
    }
    if todo.is_empty() {
        println!(
            "all {} segment(s) already in {}; nothing to simulate",
            cfg.segments,
            out.display()
        );
        return Ok(());
    }
    let total_s = todo.len() as f64 * cfg.duration_s;
    let bar = ProgressBar::new((total_s * 10.0).round() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} simulating [{bar:40}] {msg} {elapsed_precise} elapsed, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let done = Mutex::new(vec![0.0f64; todo.len()]);
    let start = Instant::now();
    let update = |slot: usize, f: f64| {
        if let Ok(mut d) = done.lock() {
            d[slot] = f;
            let sim_s: f64 = d.iter().sum::<f64>() * cfg.duration_s;
            bar.set_position((sim_s * 10.0).round() as u64);
            let rate = sim_s / start.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!("{sim_s:.1}/{total_s:.0} sim-s ({rate:.2} sim-s/s)"));
        }
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.jobs.unwrap_or(0))
        .build()
        .context("starting worker threads")?;
    let reports = pool.install(|| {
        todo.par_iter()
            .enumerate()
            .map(|(slot, &i)| {
                let path = out.join(segment_file_name(i));
                simulate_segment(&cfg, i, &path, &|f| update(slot, f))
                    .with_context(|| format!("simulating segment {i} into {}", path.display()))
            })
            .collect::<Result<Vec<_>>>()
    })?;
    bar.finish_and_clear();
    let wall = start.elapsed().as_secs_f64();
    let bytes: u64 = reports.iter().map(|r| r.bytes).sum();
    let messages: usize = reports.iter().map(|r| r.messages).sum();
    let dropped: usize = reports.iter().map(|r| r.dropped).sum();
    println!(
        "wrote {} segment(s) to {} ({:.1} MB, {messages} messages, {dropped} dropped by the latency model) \
         in {wall:.1} s: {:.2} simulated s per wall s",
        reports.len(),
        out.display(),
        bytes as f64 / 1e6,
        total_s / wall.max(1e-9),
    );
    Ok(())
}
