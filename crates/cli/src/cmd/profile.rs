//! `stalefusion profile`: histograms of capture-time offsets on arrival (paper Figure 2).

use anyhow::{Context, Result, bail};
use stalefusion_logs::LogReader;
use stalefusion_viz::plot::{HistogramPanel, histograms_rgb, save_rgb_png};
use stalefusion_viz::profile::arrival_offsets;
use std::path::PathBuf;

/// Draw the histograms of T_C - T_L (every camera against every LiDAR) and T_R - T_L (newest
/// radar point) over the log, as the detector would see them on the vehicle: at each LiDAR
/// sweep time plus a decision budget, from the messages that had arrived (log_time) by then.
/// With no staleness, -0.1 s < T_C - T_L <= 0; peaks outside show stale cameras or LiDAR.
#[derive(clap::Args)]
pub struct Args {
    /// The log (.mcap).
    #[arg(long)]
    log: PathBuf,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Decision time after each sweep's capture, milliseconds.
    #[arg(long, default_value_t = 80.0)]
    budget_ms: f64,
}

pub fn run(args: Args) -> Result<()> {
    let reader = LogReader::open(&args.log)?;
    for d in reader.damage() {
        eprintln!("warning: {d}");
    }
    if !(args.budget_ms >= 0.0 && args.budget_ms.is_finite()) {
        bail!("--budget-ms must be a non-negative number");
    }
    let offsets = arrival_offsets(&reader, (args.budget_ms * 1e6).round() as u64);
    if offsets.decisions == 0 {
        bail!(
            "{}: no LiDAR sweeps, nothing to profile",
            args.log.display()
        );
    }
    let panels = [
        HistogramPanel {
            title: "T_C - T_L",
            x_label: "seconds",
            samples: &offsets.camera_minus_lidar,
            range: (-0.35, 0.25),
            bins: 120,
        },
        HistogramPanel {
            title: "T_R - T_L",
            x_label: "seconds",
            samples: &offsets.radar_minus_lidar,
            range: (-0.35, 0.25),
            bins: 120,
        },
    ];
    let (w, h) = (1200, 450);
    let buf = histograms_rgb(&panels, w, h)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    save_rgb_png(buf, w, h, &args.out)?;
    let frac = |v: &[f64], f: &dyn Fn(f64) -> bool| {
        v.iter().filter(|&&x| f(x)).count() as f64 / v.len().max(1) as f64
    };
    let c = &offsets.camera_minus_lidar;
    println!(
        "{} decisions; T_C - T_L: {:.1} % in (-0.1, 0] s, {:.1} % camera stale (< -0.1 s), {:.1} % LiDAR stale (> 0); wrote {}",
        offsets.decisions,
        100.0 * frac(c, &|x| x > -0.1 && x <= 0.0),
        100.0 * frac(c, &|x| x <= -0.1),
        100.0 * frac(c, &|x| x > 0.0),
        args.out.display()
    );
    Ok(())
}
