//! `stalefusion table` and `stalefusion sweep-report`: combine evaluation results.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use stalefusion_data::Mode;
use stalefusion_eval::{EvalRecord, markdown_f1_intervals, markdown_table, read_json};
use stalefusion_geom::Class;
use stalefusion_run::RunConfig;
use stalefusion_viz::curves::{LinePanel, Series, save_line_panels};

/// Combine `metrics.json` files of several evaluations into one table (rows in the order
/// given; `set=model` pairs select rows).
#[derive(clap::Args)]
pub struct TableArgs {
    /// `metrics.json` files written by `stalefusion eval`.
    #[arg(long, required = true, num_args = 1..)]
    metrics: Vec<PathBuf>,
    /// Keep only these rows, as `set:model` (e.g. `camera-dropout:baseline`) [default: all].
    #[arg(long, value_delimiter = ',')]
    rows: Option<Vec<String>>,
    /// Write the table here too.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Append F1 with its 95% bootstrap interval over frames, per row and class.
    #[arg(long)]
    intervals: bool,
}

pub fn table(args: TableArgs) -> Result<()> {
    let mut records: Vec<EvalRecord> = Vec::new();
    for m in &args.metrics {
        records.extend(read_json(m)?);
    }
    if let Some(rows) = &args.rows {
        let mut picked = Vec::new();
        for row in rows {
            let (set, model) = row
                .split_once(':')
                .with_context(|| format!("row {row:?} is not set:model"))?;
            let found: Vec<EvalRecord> = records
                .iter()
                .filter(|r| r.set == set && r.model == model)
                .cloned()
                .collect();
            if found.is_empty() {
                bail!("no records for set {set:?} and model {model:?}");
            }
            picked.extend(found);
        }
        records = picked;
    }
    let mut text = markdown_table(&records);
    if args.intervals {
        text.push_str("\nF1 with its 95% bootstrap interval over the evaluated frames:\n\n");
        text.push_str(&markdown_f1_intervals(&records));
    }
    println!("{text}");
    if let Some(out) = &args.out {
        std::fs::write(out, &text).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

/// Summarize a P_S sweep: each run's F1 per class normalized by the mean F1 of the P_S = 0
/// runs (one per training seed), per set (the paper's Figure 4), as a Markdown table, CSV and
/// PNG (the mean over seeds at each P_S, the bars spanning every seed's interval).
#[derive(clap::Args)]
pub struct SweepArgs {
    /// Run directories (each with run.toml and eval/metrics.json).
    #[arg(long, required = true, num_args = 1..)]
    runs: Vec<PathBuf>,
    /// Sets to plot, one panel each.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "synchronized,camera-stale-100ms"
    )]
    sets: Vec<String>,
    /// Output directory for ps_sweep.md, ps_sweep.csv and ps_sweep.png.
    #[arg(long)]
    out: PathBuf,
}

/// The stale-sample ratio a run trained with (0 for synchronized training) and its training
/// seed.
pub fn p_s_of(run: &Path) -> Result<(f64, u64)> {
    let path = run.join("run.toml");
    let cfg: RunConfig = stalefusion_config::load(&path)?;
    let p_s = match cfg.data.sample.mode {
        Mode::Augmented { p_s, .. } => p_s,
        _ => 0.0,
    };
    Ok((p_s, cfg.train.seed))
}

/// One evaluated run of a sweep.
struct SweepRun {
    p_s: f64,
    seed: u64,
    records: Vec<EvalRecord>,
}

/// One P_S of one class in the sweep's figure: the normalized F1 of each seed and their
/// normalized intervals.
#[derive(Clone)]
struct PsPoint {
    p_s: f64,
    normalized: Vec<f64>,
    intervals: Vec<(f64, f64)>,
}

/// F1 of `class` on `set` in `records`; `None` for a class without ground truth there (the
/// table's `-`), which has no F1 rather than F1 = 0.
fn f1_record(records: &[EvalRecord], set: &str, class: Class) -> Option<EvalRecord> {
    records
        .iter()
        .find(|r| r.set == set && r.class == class && r.n_gt > 0)
        .cloned()
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

pub fn sweep(args: SweepArgs) -> Result<()> {
    let mut runs: Vec<SweepRun> = Vec::new();
    for run in &args.runs {
        let metrics = run.join("eval/metrics.json");
        if !metrics.is_file() {
            eprintln!("note: {} has no evaluation yet, left out", run.display());
            continue;
        }
        let (p_s, seed) = p_s_of(run)?;
        runs.push(SweepRun {
            p_s,
            seed,
            records: read_json(&metrics)?,
        });
    }
    runs.sort_by(|a, b| a.p_s.total_cmp(&b.p_s).then(a.seed.cmp(&b.seed)));
    let Some(smallest) = runs.first().map(|r| r.p_s) else {
        bail!("no evaluated runs");
    };
    if smallest != 0.0 {
        bail!("the sweep needs a P_S = 0 run as the baseline (smallest P_S here: {smallest})");
    }
    // The baseline F1: the mean over the P_S = 0 runs (one per seed).
    let baseline = |set: &str, class: Class| -> Option<f64> {
        mean(
            runs.iter()
                .filter(|r| r.p_s == 0.0)
                .filter_map(|r| f1_record(&r.records, set, class).map(|x| x.f1)),
        )
    };
    let mut csv = String::from("p_s,seed,set,class,f1,f1_lo,f1_hi,f1_baseline,f1_normalized\n");
    let mut md = String::from("| P_S | seed | set |");
    for c in Class::ALL {
        md.push_str(&format!(" F1 {0} | F1/F1(0) {0} |", c.name()));
    }
    md.push_str("\n|---:|---:|:---|");
    md.push_str(&"---:|---:|".repeat(Class::ALL.len()));
    md.push('\n');
    let mut panels = Vec::new();
    for set in &args.sets {
        // Per class: per P_S, the normalized F1 of each seed and its normalized intervals.
        let mut by_ps: Vec<Vec<PsPoint>> = vec![Vec::new(); Class::ALL.len()];
        for run in &runs {
            md.push_str(&format!("| {} | {} | {set} |", run.p_s, run.seed));
            for (i, class) in Class::ALL.iter().enumerate() {
                let record = f1_record(&run.records, set, *class);
                let v = record.as_ref().map(|r| r.f1);
                let b = baseline(set, *class);
                let interval = record.and_then(|r| r.f1_lo.zip(r.f1_hi));
                let norm = match (v, b) {
                    (Some(v), Some(b)) if b > 0.0 => v / b,
                    _ => f64::NAN,
                };
                csv.push_str(&format!(
                    "{},{},{set},{},{},{},{},{},{norm}\n",
                    run.p_s,
                    run.seed,
                    class.name(),
                    v.unwrap_or(f64::NAN),
                    interval.map_or(f64::NAN, |i| i.0),
                    interval.map_or(f64::NAN, |i| i.1),
                    b.unwrap_or(f64::NAN)
                ));
                let cell = match (v, interval) {
                    (Some(v), Some((lo, hi))) => format!("{v:.3} ({lo:.3}-{hi:.3})"),
                    (Some(v), None) => format!("{v:.3}"),
                    (None, _) => "-".into(),
                };
                md.push_str(&format!(
                    " {cell} | {} |",
                    if norm.is_finite() {
                        format!("{norm:.3}")
                    } else {
                        "-".into()
                    }
                ));
                let slot = match by_ps[i].iter_mut().find(|p| p.p_s == run.p_s) {
                    Some(slot) => slot,
                    None => {
                        by_ps[i].push(PsPoint {
                            p_s: run.p_s,
                            normalized: Vec::new(),
                            intervals: Vec::new(),
                        });
                        by_ps[i].last_mut().expect("just pushed")
                    }
                };
                if norm.is_finite() {
                    slot.normalized.push(norm);
                }
                // The interval, normalized by the same baseline F1.
                if let (Some((lo, hi)), Some(b)) = (interval, b.filter(|b| *b > 0.0)) {
                    slot.intervals.push((lo / b, hi / b));
                }
            }
            md.push('\n');
        }
        // The figure: the mean over seeds at each P_S; the bar spans every seed's interval.
        let series = Class::ALL
            .iter()
            .zip(&by_ps)
            .map(|(c, points)| Series {
                name: c.name().into(),
                points: points
                    .iter()
                    .map(|p| {
                        let m = mean(p.normalized.iter().copied());
                        (p.p_s, m.unwrap_or(f64::NAN))
                    })
                    .collect(),
                error_bars: points
                    .iter()
                    .filter(|p| !p.intervals.is_empty())
                    .map(|p| {
                        let lo = p
                            .intervals
                            .iter()
                            .map(|x| x.0)
                            .fold(f64::INFINITY, f64::min);
                        let hi = p
                            .intervals
                            .iter()
                            .map(|x| x.1)
                            .fold(f64::NEG_INFINITY, f64::max);
                        (p.p_s, lo, hi)
                    })
                    .collect(),
            })
            .collect();
        panels.push(LinePanel {
            title: set.clone(),
            x_label: "P_S".into(),
            y_label: "F1 / F1(P_S = 0)".into(),
            series,
            reference_y: Some(1.0),
        });
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("ps_sweep.csv"), csv)?;
    std::fs::write(args.out.join("ps_sweep.md"), &md)?;
    print!("{md}");
    match save_line_panels(&panels, &args.out.join("ps_sweep.png")) {
        Ok(()) => println!("figure: {}", args.out.join("ps_sweep.png").display()),
        // All baselines at F1 = 0 leave nothing to normalize by.
        Err(e) => eprintln!("warning: no figure ({e})"),
    }
    Ok(())
}
