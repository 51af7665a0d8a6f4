//! `stalefusion bench layers`: per-layer timings, optionally side by side with the PyTorch
//! twin (`scripts/bench/torch_twin.py`, run by `scripts/bench/torch_twin.sh`).

use anyhow::{Context, Result};
use stalefusion_bench::layers::{
    LayerOptions, comparison_table, measure_layers, read_report, report_table,
};
use stalefusion_run::model::device;

/// Measure single layers and the image backbone.
#[derive(clap::Args)]
pub struct LayersArgs {
    /// Timed repetitions per case (after the warm-up); the median is reported.
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Untimed repetitions per case before the timed ones.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Batch size (deformable attention keeps its batch of 2).
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Model preset (or model TOML) whose YOLOX backbone is measured.
    #[arg(long, default_value = "small")]
    preset: String,
    /// Only cases whose name starts with one of these, comma separated (e.g. `conv,yolox`).
    #[arg(long, value_delimiter = ',')]
    cases: Vec<String>,
    /// Backend.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Write the records as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
    /// The PyTorch twin's JSON: also print Burn ms, PyTorch ms and their ratio per case.
    #[arg(long)]
    compare: Option<std::path::PathBuf>,
}

/// Runs `stalefusion bench layers`.
pub fn run(args: LayersArgs) -> Result<()> {
    // Read the twin's file first so that a wrong path fails before minutes of measuring.
    let torch = args.compare.as_deref().map(read_report).transpose()?;
    let device = device(&args.device)?;
    let opts = LayerOptions {
        batch: args.batch,
        iters: args.iters,
        warmup: args.warmup,
        preset: args.preset.clone(),
        cases: args.cases.clone(),
    };
    let mut report = measure_layers(&opts, &device, &|case| eprintln!("measuring {case} ..."))?;
    // The name as given (`flex`) reads better in the tables than the device's Debug form.
    report.device = args.device.clone();
    println!(
        "Burn {} on {} ({}); {}; YOLOX trainable parameters: {}\n",
        report.version,
        report.device,
        report.machine,
        report.yolox,
        report.yolox_params.unwrap_or(0)
    );
    print!("{}", report_table(&report));
    if let Some(torch) = &torch {
        println!();
        print!("{}", comparison_table(&report, torch));
    }
    if let Some(path) = &args.json {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
