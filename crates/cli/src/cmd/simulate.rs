//! `stalefusion simulate`: write a simulated dataset.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_sim::config::SimConfig;
use stalefusion_sim::dataset::{missing_segments, simulate_dataset};
use std::path::PathBuf;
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
    let todo = missing_segments(&cfg, &out, args.force);
    let skipped = cfg.segments - todo.len();
    if skipped > 0 {
        eprintln!(
            "{skipped} segment(s) already present in {}, kept (use --force to redo)",
            out.display()
        );
    }
    let start = Instant::now();
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} simulating [{bar:40}] {msg} {elapsed_precise} elapsed, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress = |done_s: f64, total_s: f64| {
        bar.set_length((total_s * 10.0).round() as u64);
        bar.set_position((done_s * 10.0).round() as u64);
        let rate = done_s / start.elapsed().as_secs_f64().max(1e-9);
        bar.set_message(format!(
            "{done_s:.1}/{total_s:.0} sim-s ({rate:.2} sim-s/s)"
        ));
    };
    let reports = simulate_dataset(&cfg, &out, args.force, args.jobs.unwrap_or(0), &progress)
        .with_context(|| format!("simulating into {}", out.display()))?;
    bar.finish_and_clear();
    if reports.is_empty() {
        println!(
            "all {} segment(s) already in {}; nothing to simulate",
            cfg.segments,
            out.display()
        );
        return Ok(());
    }
    let total_s = reports.len() as f64 * cfg.duration_s;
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
