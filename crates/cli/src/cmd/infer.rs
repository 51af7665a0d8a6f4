//! `stalefusion infer`: run the detector over a log as the vehicle would.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_data::{Dataset, Mode, SampleConfig, Staleness, to_tensors};
use stalefusion_fusion::Modality;
use stalefusion_logs::{LogReader, LogWriter};
use stalefusion_run::model::{device, load};

/// Run the detector over a log as on the vehicle: at each decision time (the LiDAR sweep end
/// plus --budget-ms) a sample is assembled from what had arrived by then; a modality staler
/// than --threshold-ms, or missing, is dropped (inference-time modality dropout), a modality
/// stale below the threshold is consumed as it is (the paper's recommended policy). The
/// detections are written to --out as Foxglove SceneUpdate (3D, `/cam_<name>/detections`)
/// and ImageAnnotations (2D, `/cam_<name>/annotations`) so they overlay the log; a per-frame
/// CSV (`<out>.frames.csv`) lists staleness, the policy branch and the latency.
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
    /// Staleness above which a modality is dropped instead of consumed, ms.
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
}

/// The policy's choice for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Branch {
    /// Every modality on time (staleness within one capture period of zero).
    Fresh,
    /// A modality stale below the threshold, consumed.
    ConsumeStale(Modality),
    /// A modality staler than the threshold or missing, dropped.
    Drop(Modality),
}

impl Branch {
    fn name(self) -> String {
        match self {
            Branch::Fresh => "fresh".into(),
            Branch::ConsumeStale(m) => format!("consume-stale-{}", m.name()),
            Branch::Drop(m) => format!("drop-{}", m.name()),
        }
    }
}

/// Staleness below this counts as on time (phase jitter, not a missed frame), seconds.
const ON_TIME_S: f64 = 0.02;

/// The paper's recommended on-vehicle policy for one sample: drop the stalest modality that
/// is missing or staler than `threshold_s`, else consume (possibly stale) data.
pub fn policy(s: &Staleness, threshold_s: f64) -> Branch {
    let staleness = [
        (Modality::Lidar, s.lidar_s),
        (Modality::Camera, Some(s.camera_s)),
        (Modality::Radar, s.radar_s),
    ];
    let mut worst: Option<(Modality, f64)> = None;
    let mut stale: Option<(Modality, f64)> = None;
    for (m, v) in staleness {
        let v = v.unwrap_or(f64::INFINITY);
        if v > threshold_s && worst.is_none_or(|(_, w)| v > w) {
            worst = Some((m, v));
        }
        if v > ON_TIME_S && v <= threshold_s && stale.is_none_or(|(_, w)| v > w) {
            stale = Some((m, v));
        }
    }
    match (worst, stale) {
        (Some((m, _)), _) => Branch::Drop(m),
        (None, Some((m, _))) => Branch::ConsumeStale(m),
        (None, None) => Branch::Fresh,
    }
}

pub fn run(args: Args) -> Result<()> {
    if !(args.threshold_ms.is_finite() && args.threshold_ms >= 0.0) {
        bail!("--threshold-ms must be >= 0, got {}", args.threshold_ms);
    }
    let device = device(&args.device)?;
    let (model, model_cfg) = load(&args.checkpoint, &device)
        .with_context(|| format!("loading the model from {}", args.checkpoint.display()))?;
    let mut sample_cfg = SampleConfig {
        mode: Mode::OnVehicle {
            budget_s: args.budget_ms / 1000.0,
        },
        ..SampleConfig::default()
    };
    if let Some(cams) = &args.cameras {
        sample_cfg.cameras = cams.clone();
    }
    let ds = Dataset::open(std::slice::from_ref(&args.log), sample_cfg)
        .with_context(|| format!("opening {}", args.log.display()))?;
    for line in ds.report() {
        eprintln!("note: {line}");
    }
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
        "t_l_ns,camera,t_c_ns,camera_staleness_ms,lidar_staleness_ms,radar_staleness_ms,branch,\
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
        let branch = policy(&sample.meta.staleness, args.threshold_ms / 1000.0);
        let drop = match branch {
            Branch::Drop(m) => Some(m),
            _ => None,
        };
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
            .write_detections(&sample.meta.camera, sample.meta.t_c, &dets, arrival)
            .with_context(|| format!("writing {}", args.out.display()))?;
        let ms =
            |v: Option<f64>| v.map_or_else(|| "missing".to_string(), |s| format!("{:.1}", s * 1e3));
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{:.2},{:.2},{}\n",
            sample.meta.t_l,
            sample.meta.camera,
            sample.meta.t_c,
            ms(Some(sample.meta.staleness.camera_s)),
            ms(sample.meta.staleness.lidar_s),
            ms(sample.meta.staleness.radar_s),
            branch.name(),
            assemble * 1e3,
            model_s * 1e3,
            dets.len()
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
    latencies.sort_by(f64::total_cmp);
    let pct = |p: f64| {
        latencies
            .get(((latencies.len() as f64 - 1.0) * p).round() as usize)
            .map_or(f64::NAN, |v| v * 1e3)
    };
    println!(
        "{} frames ({failed} failed) -> {} and {}",
        latencies.len(),
        args.out.display(),
        csv_path.display()
    );
    println!(
        "model latency per frame: median {:.1} ms, p90 {:.1} ms, max {:.1} ms",
        pct(0.5),
        pct(0.9),
        pct(1.0)
    );
    for (b, n) in &branches {
        println!("  {b}: {n} frames");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(camera_s: f64, lidar_s: Option<f64>, radar_s: Option<f64>) -> Staleness {
        Staleness {
            camera_s,
            lidar_s,
            radar_s,
        }
    }

    #[test]
    fn the_policy_consumes_below_the_threshold_and_drops_above_or_missing() {
        let t = 0.15;
        assert_eq!(policy(&st(0.0, Some(0.0), Some(0.01)), t), Branch::Fresh);
        assert_eq!(
            policy(&st(0.1, Some(0.0), Some(0.0)), t),
            Branch::ConsumeStale(Modality::Camera)
        );
        assert_eq!(
            policy(&st(0.2, Some(0.0), Some(0.0)), t),
            Branch::Drop(Modality::Camera)
        );
        assert_eq!(
            policy(&st(0.0, None, Some(0.0)), t),
            Branch::Drop(Modality::Lidar)
        );
        // Two modalities over the threshold: the stalest (a missing one counts as infinitely
        // stale) is dropped.
        assert_eq!(
            policy(&st(0.3, Some(0.2), None), t),
            Branch::Drop(Modality::Radar)
        );
        assert_eq!(
            policy(&st(0.3, Some(0.2), Some(0.0)), t),
            Branch::Drop(Modality::Camera)
        );
        assert_eq!(Branch::Drop(Modality::Camera).name(), "drop-camera");
        assert_eq!(
            Branch::ConsumeStale(Modality::Lidar).name(),
            "consume-stale-lidar"
        );
    }
}
