//! `stalefusion bench`: whole-pipeline figures.

use anyhow::{Context, Result};
use stalefusion_bench::model::{
    ModelFigures, bench_samples, export_batch, loader_samples_per_s, measure,
};
use stalefusion_data::SampleConfig;
use stalefusion_run::model::device;

/// Benchmarks. Figures depend on the machine; quote medians and compare within one run.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Per model preset: parameters, GFLOPs per frame, inference latency at batch 1, training
    /// step time and throughput, achieved GFLOP/s; on real simulated samples.
    Model(ModelArgs),
    /// Per layer type (3x3 conv, batch norm, SiLU, deformable attention, the YOLOX backbone):
    /// median times on fixed shapes, optionally side by side with the PyTorch twin's JSON
    /// (`scripts/bench/torch_twin.sh`).
    Layers(super::bench_layers::LayersArgs),
}

/// Measure model presets.
#[derive(clap::Args)]
pub struct ModelArgs {
    /// Presets (or model TOML paths), comma separated.
    #[arg(long, value_delimiter = ',', default_value = "tiny,small")]
    presets: Vec<String>,
    /// Batch size of the training step.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Timed repetitions (after one warm-up).
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Also measure inference without the per-point time-offset (dt) feature and report the
    /// overhead of dt.
    #[arg(long)]
    dt_ablation: bool,
    /// Backend.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
    /// Write the bench's input batches (batch 1 and the training batch) and the first
    /// preset's parameter counts per part into this directory, for the PyTorch twin of the
    /// whole detector (`scripts/bench/torch_model_twin.py --inputs DIR`).
    #[arg(long, value_name = "DIR")]
    export_inputs: Option<std::path::PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    match args.command {
        Command::Model(a) => model(a),
        Command::Layers(a) => super::bench_layers::run(a),
    }
}

fn model(args: ModelArgs) -> Result<()> {
    let device = device(&args.device)?;
    let dir = tempfile::tempdir().context("temporary directory")?;
    let mut figures: Vec<ModelFigures> = Vec::new();
    let mut configs = vec![SampleConfig::default()];
    if args.dt_ablation {
        configs.push(SampleConfig {
            dt_feature: false,
            ..SampleConfig::default()
        });
    }
    // The default config's samples, for --export-inputs.
    let mut default_samples = None;
    for cfg in &configs {
        let samples = bench_samples(dir.path(), args.batch.max(1), cfg.clone())?;
        for preset in &args.presets {
            eprintln!("measuring {preset} (dt feature {}) ...", cfg.dt_feature);
            figures.push(measure(
                preset,
                &samples,
                cfg,
                args.batch.max(1),
                args.iters.max(1),
                &device,
            )?);
        }
        default_samples.get_or_insert(samples);
    }
    println!(
        "{} on {}\n",
        args.device,
        stalefusion_bench::model::machine_words()
    );
    print_table(args.batch, &figures);
    print_parts(&figures);
    if args.dt_ablation {
        print_dt_overhead(&args.presets, &figures);
    }
    // Training must never wait for data: the loader (2 workers, as the run configs) against
    // the training consumption measured above.
    let loader = loader_samples_per_s(
        dir.path(),
        SampleConfig::default(),
        args.batch.max(1),
        2,
        20,
        &device,
    )?;
    for f in figures.iter().filter(|f| f.dt_feature) {
        let consumed = f.train_batch as f64 / f.train_step_s;
        println!(
            "{}: loader {loader:.1} samples/s (2 workers, batched to tensors) vs training {consumed:.2} \
             samples/s: {:.0}x",
            f.preset,
            loader / consumed
        );
    }
    if let (Some(out), Some(samples)) = (&args.export_inputs, &default_samples) {
        export_inputs(out, &figures, samples)?;
    }
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&figures)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The bench's batches (batch 1 and the training batch: the `samples` `measure` ran on) and
/// the first preset's parameter counts per part, under `out`.
fn export_inputs(
    out: &std::path::Path,
    figures: &[ModelFigures],
    samples: &[stalefusion_data::Sample],
) -> Result<()> {
    let cpu = device("flex")?;
    for n in [1, samples.len()] {
        let b = stalefusion_data::to_tensors(&samples[..n], &cpu)?;
        export_batch(&out.join(format!("batch{n}")), &b)?;
    }
    if let Some(f) = figures.first() {
        let [lidar, radar, backbone, neck, head, dense] = f.params_parts;
        let params = serde_json::json!({
            "preset": f.preset, "lidar": lidar, "radar": radar, "backbone": backbone,
            "neck": neck, "head": head, "dense": dense, "total": f.params,
        });
        let path = out.join("params.json");
        std::fs::write(&path, serde_json::to_string_pretty(&params)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    eprintln!("wrote the bench inputs to {}", out.display());
    Ok(())
}

/// The figures as a markdown table, one row per preset and `dt` setting.
fn print_table(batch: usize, figures: &[ModelFigures]) {
    println!(
        "| preset | image | dt | params (M) | GFLOPs/frame | inference, batch 1 (ms) | GFLOP/s | \
         train step, batch {} (s) | samples/s | GFLOP/s |",
        batch
    );
    println!("|---|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for f in figures {
        println!(
            "| {} | {}x{} | {} | {:.2} | {:.2} | {:.1} | {:.1} | {:.3} | {:.2} | {:.1} |",
            f.preset,
            f.image.0,
            f.image.1,
            if f.dt_feature { "on" } else { "off" },
            f.params as f64 / 1e6,
            f.gflops,
            f.infer_s * 1e3,
            f.infer_gflops_per_s(),
            f.train_step_s,
            f.train_batch as f64 / f.train_step_s,
            f.train_gflops_per_s(),
        );
    }
}

/// Per part and per phase, memory and GFLOPs of each preset (with the `dt` feature).
fn print_parts(figures: &[ModelFigures]) {
    for f in figures.iter().filter(|f| f.dt_feature) {
        let ms = f.infer_parts_s.map(|s| s * 1e3);
        println!(
            "{}: inference by part (ms): LiDAR {:.1}, radar {:.1}, image backbone {:.1}, fusion neck \
             {:.1}, DINO head {:.1}, post-processing {:.1}",
            f.preset, ms[0], ms[1], ms[2], ms[3], ms[4], ms[5]
        );
        let [fw, bw, opt] = f.train_parts_s;
        println!(
            "{}: training step by phase (s): forward + losses {fw:.3}, backward {bw:.3}, optimizer \
             {opt:.3}",
            f.preset
        );
        let ms = f.train_by_part_s.map(|s| s * 1e3);
        println!(
            "{}: forward + backward by part alone, batch {} (ms): LiDAR {:.1}, radar {:.1}, image \
             backbone {:.1}, fusion neck {:.1}, DINO head with losses {:.1}",
            f.preset, f.train_batch, ms[0], ms[1], ms[2], ms[3], ms[4]
        );
        let [l, r, b, n, h, d] = f.params_parts;
        println!(
            "{}: parameters by part: LiDAR {l}, radar {r}, image backbone {b}, fusion neck {n}, \
             DINO head {h}, dense heads {d}",
            f.preset
        );
        if let (Some(i), Some(t)) = (f.infer_peak_rss, f.train_peak_rss) {
            println!(
                "{}: peak resident memory (MiB): inference {:.0}, training step (batch {}) {:.0}",
                f.preset,
                i as f64 / (1u64 << 20) as f64,
                f.train_batch,
                t as f64 / (1u64 << 20) as f64
            );
        }
        let [l, r, b, n, h] = f.gflops_parts;
        println!(
            "{}: GFLOPs per frame by part: LiDAR {l:.3}, radar {r:.3}, image backbone {b:.3}, \
             fusion neck {n:.3}, DINO head {h:.3}",
            f.preset
        );
    }
}

/// What the `dt` feature costs at inference, per preset.
fn print_dt_overhead(presets: &[String], figures: &[ModelFigures]) {
    for preset in presets {
        let with = figures.iter().find(|f| &f.preset == preset && f.dt_feature);
        let without = figures
            .iter()
            .find(|f| &f.preset == preset && !f.dt_feature);
        if let (Some(a), Some(b)) = (with, without) {
            println!(
                "{preset}: dt feature inference overhead {:+.2} % ({:.1} vs {:.1} ms)",
                100.0 * (a.infer_s / b.infer_s - 1.0),
                a.infer_s * 1e3,
                b.infer_s * 1e3
            );
        }
    }
}
