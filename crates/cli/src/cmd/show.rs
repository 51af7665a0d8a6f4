//! `stalefusion show`: one camera image with LiDAR points and boxes (paper Figure 1).

use anyhow::{Context, Result};
use stalefusion_logs::LogReader;
use stalefusion_viz::show::{ShowOptions, render};
use std::path::PathBuf;

/// Draw the camera image closest to a time with the LiDAR points of the sweep at that time
/// projected into it (motion-compensated to the synchronized camera time, coloured by
/// -log(range): near = red, far = blue) and the ground-truth 3D boxes (Car yellow, Cyc cyan,
/// Ped magenta). With --camera-staleness the image is an older frame while points and boxes
/// stay on time: the misalignment a detector sees when the camera is stale.
#[derive(clap::Args)]
pub struct Args {
    /// The log (.mcap).
    #[arg(long)]
    log: PathBuf,
    /// Time, seconds from the log's first ego pose.
    #[arg(long)]
    time: f64,
    /// Camera name, e.g. front (see the /cam_<name>/image topics).
    #[arg(long)]
    camera: String,
    /// Camera staleness in seconds: show the frame this much older than the synchronized one.
    #[arg(long, default_value_t = 0.0)]
    camera_staleness: f64,
    /// Do not draw ground-truth boxes.
    #[arg(long)]
    no_boxes: bool,
    /// Show an assembled training/evaluation sample instead: synchronized,
    /// camera-stale-<ms>ms, lidar-stale-<ms>ms, radar-stale-<ms>ms, augmented, on-vehicle.
    /// Points are then coloured by dt = T_C - T_i (red = older than the image, blue = newer),
    /// radar points ringed in white, ignore-flagged boxes grey. Where the frame is not the
    /// on-time one, both reference conventions are drawn side by side (docs/data.md): on-time
    /// (points and boxes stay on time, the image is misaligned) and capture (everything moved
    /// to the frame's time).
    #[arg(long)]
    mode: Option<String>,
    /// With --mode: draw only this reference convention (on-time or capture).
    #[arg(long)]
    reference: Option<String>,
    /// Seed of the augmentation draws (with --mode augmented).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    if let Some(mode) = &args.mode {
        return show_sample(&args, mode);
    }
    let reader = LogReader::open(&args.log)?;
    for d in reader.damage() {
        eprintln!("warning: {d}");
    }
    let opts = ShowOptions {
        time_s: args.time,
        camera: args.camera.clone(),
        camera_staleness_s: args.camera_staleness,
        boxes: !args.no_boxes,
    };
    let (img, report) = render(&reader, &opts)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    img.save_with_format(&args.out, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "T_L = {:.3} s, synchronized T_C = {:.3} s, shown frame T_C = {:.3} s (staleness {:.0} ms); \
         {} points, {} boxes; wrote {}",
        report.t_l as f64 * 1e-9,
        report.t_c_sync as f64 * 1e-9,
        report.t_c_shown as f64 * 1e-9,
        (report.t_c_sync as f64 - report.t_c_shown as f64) * 1e-6,
        report.points,
        report.boxes,
        args.out.display()
    );
    Ok(())
}

/// `--mode`: assemble the sample of the sweep closest to `--time` for `--camera` and draw it.
fn show_sample(args: &Args, mode: &str) -> Result<()> {
    use rand::SeedableRng;
    use stalefusion_data::Reference;
    let mut cfg = stalefusion_data::SampleConfig::default();
    cfg.mode = crate::cmd::dataset::parse_mode(mode, &cfg)?;
    let references = match &args.reference {
        Some(name) => vec![Reference::from_name(name).map_err(anyhow::Error::msg)?],
        None => vec![Reference::OnTime, Reference::Capture],
    };
    // One dataset per convention: the same keys, the same draws.
    let datasets = references
        .iter()
        .map(|&reference| {
            stalefusion_data::Dataset::open(
                std::slice::from_ref(&args.log),
                stalefusion_data::SampleConfig {
                    reference,
                    ..cfg.clone()
                },
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let dataset = &datasets[0];
    let reader = LogReader::open(&args.log)?;
    let key = key_near(args, dataset, &reader)?;
    let mut samples = Vec::new();
    for ds in &datasets {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
        samples.push(ds.sample(key, &mut rng)?);
    }
    // One picture where the conventions agree (the frame is the on-time one).
    if samples.len() == 2 && samples[0].meta.t_ref == samples[1].meta.t_ref {
        samples.truncate(1);
    }
    let img = draw_panels(&reader, &args.camera, &samples)?;
    let sample = &samples[0];
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    img.save_with_format(&args.out, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let st = &sample.meta.staleness;
    println!(
        "mode {} ({}): T_C = {:.3} s (on time {:.3} s), staleness camera {:.0} ms, LiDAR {}, \
         radar {}; {} LiDAR + {} radar points, {} targets ({} ignored); wrote {}",
        sample.meta.mode,
        samples
            .iter()
            .map(|s| s.meta.reference.name())
            .collect::<Vec<_>>()
            .join(" | "),
        sample.meta.t_c as f64 * 1e-9,
        sample.meta.t_c_on_time as f64 * 1e-9,
        st.camera_s * 1e3,
        st.lidar_s
            .map_or("-".into(), |x| format!("{:.0} ms", x * 1e3)),
        st.radar_s
            .map_or("-".into(), |x| format!("{:.0} ms", x * 1e3)),
        sample.lidar.len(),
        sample.radar.len(),
        sample.targets.len(),
        sample.targets.iter().filter(|t| t.ignore).count(),
        args.out.display()
    );
    for w in &sample.warnings {
        eprintln!("warning: {w}");
    }
    Ok(())
}

/// The sample key of `--camera` whose sweep is closest to `--time` (seconds from the log's
/// first pose).
fn key_near(
    args: &Args,
    dataset: &stalefusion_data::Dataset,
    reader: &LogReader,
) -> Result<stalefusion_data::SampleKey> {
    let cameras = dataset.cameras(0);
    let cam = cameras
        .iter()
        .position(|c| *c == args.camera)
        .with_context(|| {
            format!(
                "no camera {:?} in {} (cameras: {})",
                args.camera,
                args.log.display(),
                cameras.join(", ")
            )
        })?;
    let (start, _) = reader
        .ego_track()
        .span()
        .context("the log has no ego poses on /tf")?;
    let t = start + stalefusion_geom::to_nanos(args.time);
    let lidar = reader
        .lidars()
        .first()
        .cloned()
        .context("the log has no LiDAR")?;
    let sweeps = reader.lidar_sweeps(&lidar);
    // The key whose sweep is closest to the requested time, for this camera.
    let key = dataset
        .keys()
        .iter()
        .filter(|k| k.camera as usize == cam)
        .min_by_key(|k| {
            sweeps
                .get(k.sweep as usize)
                .map_or(u64::MAX, |e| e.publish_time.abs_diff(t))
        })
        .copied()
        .context("no sample can be assembled for this camera")?;
    Ok(key)
}

/// The samples drawn on their camera frames, side by side under captions when there are
/// several (one per reference convention).
fn draw_panels(
    reader: &LogReader,
    camera: &str,
    samples: &[stalefusion_data::Sample],
) -> Result<image::RgbImage> {
    let mut panels = Vec::new();
    for s in samples {
        let frame = reader
            .closest_camera_frame(camera, s.meta.t_c)?
            .context("the sample's camera frame is not in the log")?;
        let caption = format!(
            "{}: points and boxes at {:.3} s, image at {:.3} s",
            s.meta.reference.name(),
            s.meta.t_ref as f64 * 1e-9,
            s.meta.t_c as f64 * 1e-9
        );
        panels.push((
            caption,
            stalefusion_viz::show::render_sample(s, &frame.jpeg)?,
        ));
    }
    let img = if panels.len() == 1 {
        panels.remove(0).1
    } else {
        let row: Vec<(&str, &image::RgbImage)> =
            panels.iter().map(|(c, i)| (c.as_str(), i)).collect();
        stalefusion_viz::plot::captioned_row(&row)?
    };
    Ok(img)
}
