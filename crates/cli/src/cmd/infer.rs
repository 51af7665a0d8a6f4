//! `stalefusion infer`: run the detector over a log as the vehicle would.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_data::{Dataset, Mode, Reference, Sample, SampleConfig, to_tensors};
use stalefusion_logs::{LogReader, LogWriter};
use stalefusion_run::Policy;
use stalefusion_run::model::{device, load, locate};

/// Run the detector over a log as on the vehicle: at each decision time (the LiDAR sweep end
/// plus --budget-ms) a sample is assembled from what had arrived by then; by default
/// (--policy threshold, the paper's recommendation) a modality staler than --threshold-ms,
/// or missing, is dropped (inference-time modality dropout), a modality stale below the
/// threshold is consumed as it is. The
/// detections are written to --out as Foxglove SceneUpdate (3D, `/cam_<name>/detections`)
/// and ImageAnnotations (2D, `/cam_<name>/annotations`) so they overlay the log; a per-frame
/// CSV (`<out>.frames.csv`) lists staleness, the policy branch and the latency. Under the
/// `on-time` reference convention (docs/data.md) the detections are at this cycle's on-time
/// camera time even when the image is stale, so a tracker gets fresh boxes.
#[derive(clap::Args)]
pub struct Args {
    /// The model: a run directory, a model directory or a checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// The log to run on (.mcap).
    #[arg(long)]
    log: PathBuf,
    /// Output log with the detections (.mcap).
    #[arg(long)]
    out: PathBuf,
    /// What to do with stale data: threshold (the paper's: drop a modality staler than
    /// --threshold-ms or missing, consume one stale below it), consume (everything that
    /// arrived, however stale), drop (every modality that is not on time) or
    /// drop-<camera|lidar|radar> (that modality whenever it is not on time, any other
    /// consumed however stale).
    #[arg(long, default_value = "threshold")]
    policy: String,
    /// Staleness above which a modality is dropped instead of consumed, ms (--policy threshold).
    #[arg(long, default_value_t = 150.0)]
    threshold_ms: f64,
    /// Time from the sweep end to the decision, ms.
    #[arg(long, default_value_t = 80.0)]
    budget_ms: f64,
    /// Only these cameras (comma separated) [default: all].
    #[arg(long, value_delimiter = ',')]
    cameras: Option<Vec<String>>,
    /// Also draw every frame's detections as PNG into this directory.
    #[arg(long)]
    png_dir: Option<PathBuf>,
    /// At most this many frames (evenly spread) [default: all].
    #[arg(long)]
    max_frames: Option<usize>,
    /// Backend.
    #[arg(long, default_value = "flex")]
    device: String,
    /// Reference convention, on-time or capture [default: the one the model was trained with,
    /// from its run.toml; else on-time].
    #[arg(long)]
    reference: Option<String>,
}

pub fn run(args: Args) -> Result<()> {
    let policy = Policy::from_name(&args.policy, args.threshold_ms / 1000.0)
        .map_err(|m| anyhow::anyhow!("--policy / --threshold-ms: {m}"))?;
    let device = device(&args.device)?;
    let (model, model_cfg) = load(&args.checkpoint, &device)
        .with_context(|| format!("loading the model from {}", args.checkpoint.display()))?;
    let ds = open_log(&args)?;
    let reader =
        LogReader::open(&args.log).with_context(|| format!("opening {}", args.log.display()))?;
    let indices = match args.max_frames {
        Some(n) => stalefusion_run::evaluate::spread(ds.len(), n),
        None => (0..ds.len()).collect(),
    };
    if let Some(dir) = &args.png_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut writer =
        LogWriter::create(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar = ProgressBar::new(indices.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} inference [{bar:30}] {pos}/{len} frames {per_sec}, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut csv = String::from(
        "t_l_ns,camera,t_c_ns,t_ref_ns,camera_staleness_ms,lidar_staleness_ms,radar_staleness_ms,branch,\
         assemble_ms,model_ms,detections\n",
    );
    let mut branches: BTreeMap<String, usize> = BTreeMap::new();
    let mut latencies = Vec::with_capacity(indices.len());
    let mut failed = 0usize;
    for &i in &indices {
        bar.inc(1);
        let t0 = Instant::now();
        let sample = match ds.sample_at(i, 0, 0) {
            Ok(s) => s,
            Err(e) => {
                failed += 1;
                eprintln!("warning: frame {i}: {e}");
                continue;
            }
        };
        let assemble = t0.elapsed().as_secs_f64();
        let branch = policy.decide(&sample.meta.staleness);
        let drop = branch.dropped();
        let t1 = Instant::now();
        let batch = to_tensors(std::slice::from_ref(&sample), &device)?;
        let dets = model
            .detect(&batch, drop.as_slice(), &model_cfg)?
            .into_iter()
            .next()
            .unwrap_or_default();
        let model_s = t1.elapsed().as_secs_f64();
        latencies.push(model_s);
        *branches.entry(branch.name()).or_default() += 1;
        let decision = sample.meta.decision_time.unwrap_or(sample.meta.t_l);
        let arrival = decision + (model_s * 1e9) as u64;
        writer
            .write_detections(&sample.meta.camera, sample.meta.t_ref, &dets, arrival)
            .with_context(|| format!("writing {}", args.out.display()))?;
        csv.push_str(&csv_row(
            &sample,
            &branch.name(),
            assemble,
            model_s,
            dets.len(),
        ));
        if let Some(dir) = &args.png_dir
            && let Ok(Some(frame)) =
                reader.closest_camera_frame(&sample.meta.camera, sample.meta.t_c)
        {
            let img = stalefusion_viz::show::render_detections(&sample, &frame.jpeg, &dets)?;
            let path = dir.join(format!("{}_{}.png", sample.meta.t_l, sample.meta.camera));
            img.save(&path)
                .with_context(|| format!("writing {}", path.display()))?;
        }
    }
    bar.finish_and_clear();
    writer
        .finish()
        .with_context(|| format!("finishing {}", args.out.display()))?;
    let csv_path = PathBuf::from(format!("{}.frames.csv", args.out.display()));
    std::fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    println!(
        "{} frames ({failed} failed, policy {}) -> {} and {}",
        latencies.len(),
        policy.name(),
        args.out.display(),
        csv_path.display()
    );
    println!("{}", latency_line(latencies));
    for (b, n) in &branches {
        println!("  {b}: {n} frames");
    }
    Ok(())
}

/// The log as an on-vehicle dataset: samples at each decision time, under the reference
/// convention of `--reference` or of the model's run.
fn open_log(args: &Args) -> Result<Dataset> {
    let trained = locate(&args.checkpoint)?
        .trained_sample_config()?
        .unwrap_or_default();
    let reference = match &args.reference {
        Some(name) => Reference::from_name(name).map_err(anyhow::Error::msg)?,
        None => trained.reference,
    };
    println!("reference convention: {}", reference.name());
    // The trained assembly (features, image size, pillars), on the vehicle's clock where the
    // log has arrival times; an imported dataset has capture times only, so every
    // synchronized pair is run instead.
    let has_arrivals = stalefusion_logs::LogReader::open(&args.log)
        .with_context(|| format!("opening {}", args.log.display()))?
        .has_arrival_times();
    let mode = if has_arrivals {
        Mode::OnVehicle {
            budget_s: args.budget_ms / 1000.0,
        }
    } else {
        eprintln!(
            "note: {} has capture times only (no arrival times): running every synchronized \
             (sweep, camera) pair instead of replaying the vehicle's clock",
            args.log.display()
        );
        Mode::Synchronized
    };
    let mut sample_cfg = SampleConfig {
        mode,
        reference,
        ..trained
    };
    if let Some(cams) = &args.cameras {
        sample_cfg.cameras = cams.clone();
    }
    let ds = Dataset::open(std::slice::from_ref(&args.log), sample_cfg)
        .with_context(|| format!("opening {}", args.log.display()))?;
    for line in ds.report() {
        eprintln!("note: {line}");
    }
    Ok(ds)
}

/// One frame's line of the frames CSV (times in ns, staleness and latency in ms).
fn csv_row(sample: &Sample, branch: &str, assemble_s: f64, model_s: f64, dets: usize) -> String {
    let ms =
        |v: Option<f64>| v.map_or_else(|| "missing".to_string(), |s| format!("{:.1}", s * 1e3));
    let m = &sample.meta;
    format!(
        "{},{},{},{},{},{},{},{},{:.2},{:.2},{}\n",
        m.t_l,
        m.camera,
        m.t_c,
        m.t_ref,
        ms(Some(m.staleness.camera_s)),
        ms(m.staleness.lidar_s),
        ms(m.staleness.radar_s),
        branch,
        assemble_s * 1e3,
        model_s * 1e3,
        dets
    )
}

/// Median, p90 and max of the per-frame model latencies (seconds), as a line in ms.
fn latency_line(mut latencies: Vec<f64>) -> String {
    latencies.sort_by(f64::total_cmp);
    let pct = |p: f64| {
        latencies
            .get(((latencies.len() as f64 - 1.0) * p).round() as usize)
            .map_or(f64::NAN, |v| v * 1e3)
    };
    format!(
        "model latency per frame: median {:.1} ms, p90 {:.1} ms, max {:.1} ms",
        pct(0.5),
        pct(0.9),
        pct(1.0)
    )
}
