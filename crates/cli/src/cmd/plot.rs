//! `stalefusion plot`: the training curves of a run as a PNG.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use stalefusion_train::metrics::{METRICS_FILE, loss_by_kind, moving_average, read};
use stalefusion_viz::curves::{LinePanel, Series, save_line_panels};

/// Draw a run's training curves from its metrics.jsonl: the total loss, the loss terms summed
/// by kind (class, bbox, giou, 3d over all decoder layers, encoder and denoising queries), the
/// learning rate and the throughput, each against the step.
#[derive(clap::Args)]
pub struct Args {
    /// The run directory (with metrics.jsonl).
    #[arg(long)]
    run: PathBuf,
    /// Output PNG [default: <run>/curves.png].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Moving-average window of the loss curves, in logged steps (1: raw).
    #[arg(long, default_value_t = 9)]
    smooth: usize,
}

fn series(name: &str, points: &[(u64, f64)]) -> Series {
    Series {
        name: name.to_string(),
        points: points.iter().map(|&(s, v)| (s as f64, v)).collect(),
        error_bars: Vec::new(),
    }
}

fn panel(title: &str, y_label: &str, series: Vec<Series>) -> LinePanel {
    LinePanel {
        title: title.to_string(),
        x_label: "step".to_string(),
        y_label: y_label.to_string(),
        series,
        reference_y: None,
    }
}

pub fn run(args: Args) -> Result<()> {
    let path = args.run.join(METRICS_FILE);
    let records = read(&path)?;
    if records.is_empty() {
        bail!("{}: no logged steps yet", path.display());
    }
    let pick = |f: fn(&stalefusion_train::metrics::MetricsRecord) -> f64| -> Vec<(u64, f64)> {
        records.iter().map(|r| (r.step, f(r))).collect()
    };
    let smooth = |p: &[(u64, f64)]| moving_average(p, args.smooth);
    let kinds: Vec<Series> = loss_by_kind(&records)
        .iter()
        .map(|(kind, points)| series(kind, &smooth(points)))
        .collect();
    let panels = [
        panel(
            "total loss",
            "loss",
            vec![series("total", &smooth(&pick(|r| r.loss)))],
        ),
        panel("loss terms by kind", "loss", kinds),
        panel("learning rate", "lr", vec![series("lr", &pick(|r| r.lr))]),
        panel(
            "throughput",
            "samples / s",
            vec![series("samples/s", &pick(|r| r.samples_per_s))],
        ),
    ];
    let out = args.out.unwrap_or_else(|| args.run.join("curves.png"));
    save_line_panels(&panels, &out).with_context(|| format!("writing {}", out.display()))?;
    let last = records.last().map_or(0, |r| r.step);
    println!(
        "{} logged steps (up to step {last}) drawn to {}",
        records.len(),
        out.display()
    );
    Ok(())
}
