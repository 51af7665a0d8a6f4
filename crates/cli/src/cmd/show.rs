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
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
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
