//! `stalefusion import`: convert a public dataset into stalefusion logs.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use stalefusion_import::nuscenes::{ImportOptions, Tables, import_scenes};

/// Convert a public dataset into stalefusion logs (one .mcap per scene), readable by every
/// other command.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    dataset: Dataset,
}

#[derive(clap::Subcommand)]
enum Dataset {
    /// nuScenes (v1.0 schema): every scene, or those named, into `<out>/<scene>.mcap`. All
    /// sweeps, images and radar scans of a scene are written; labels at the keyframes.
    /// nuScenes has capture times only, so arrival times equal capture times. Scenes already
    /// imported are kept (the command resumes); `--force` rewrites them.
    Nuscenes(NuscenesArgs),
}

#[derive(clap::Args)]
struct NuscenesArgs {
    /// The dataroot: holds `samples/`, `sweeps/` and the version's table directory.
    #[arg(long)]
    dataroot: PathBuf,
    /// The table version: v1.0-mini, v1.0-trainval or v1.0-test.
    #[arg(long, default_value = "v1.0-mini")]
    version: String,
    /// Only these scenes (comma separated names, e.g. scene-0061,scene-0103) [default: all].
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<String>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Rewrite scenes already imported.
    #[arg(long)]
    force: bool,
    /// Where the LiDAR's rotation ends, degrees of azimuth (x forward = 0, counter-clockwise
    /// positive): the per-point capture times are reconstructed from it.
    #[arg(long, default_value_t = 180.0)]
    lidar_cut_deg: f64,
    /// The LiDAR turns counter-clockwise seen from above (nuScenes' turns clockwise; the
    /// simulator's, in a dataroot written by `stalefusion export nuscenes`, counter-clockwise).
    #[arg(long)]
    lidar_counter_clockwise: bool,
    /// One LiDAR rotation, seconds (0.05 for nuScenes' 20 Hz; 0.1 for the simulator's).
    #[arg(long, default_value_t = stalefusion_import::nuscenes::LIDAR_PERIOD_S)]
    lidar_period_s: f64,
}

pub fn run(args: Args) -> Result<()> {
    match args.dataset {
        Dataset::Nuscenes(a) => nuscenes(a),
    }
}

fn nuscenes(args: NuscenesArgs) -> Result<()> {
    let start = Instant::now();
    let tables = Tables::load(&args.dataroot, &args.version)?;
    anyhow::ensure!(
        args.lidar_period_s.is_finite() && args.lidar_period_s > 0.0,
        "--lidar-period-s must be > 0, got {}",
        args.lidar_period_s
    );
    let opts = ImportOptions {
        lidar_cut_azimuth_deg: args.lidar_cut_deg,
        lidar_clockwise: !args.lidar_counter_clockwise,
        lidar_period_s: args.lidar_period_s,
        force: args.force,
    };
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} importing [{bar:40}] {pos}/{len} scenes, ETA {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.jobs.unwrap_or(0))
        .build()
        .context("starting the worker threads")?;
    let summaries = pool.install(|| {
        import_scenes(
            &tables,
            &args.version,
            &args.scenes,
            &args.out,
            &opts,
            &progress,
        )
    })?;
    bar.finish_and_clear();
    let written: Vec<_> = summaries.iter().filter(|s| !s.skipped).collect();
    let kept = summaries.len() - written.len();
    if kept > 0 {
        eprintln!(
            "{kept} scene(s) already in {}, kept (use --force to redo)",
            args.out.display()
        );
    }
    let bytes: u64 = written.iter().map(|s| s.bytes).sum();
    let mut labels = [0usize; 3];
    let mut left_out = std::collections::BTreeMap::<String, usize>::new();
    for s in &written {
        for (k, n) in s.labels.iter().enumerate() {
            labels[k] += n;
        }
        for (c, n) in &s.left_out {
            *left_out.entry(c.clone()).or_default() += n;
        }
    }
    let wall = start.elapsed().as_secs_f64();
    println!(
        "imported {} scene(s) into {} ({:.1} MB) in {wall:.1} s ({:.1} scenes per minute); \
         labels: {} Car, {} Cyc, {} Ped",
        written.len(),
        args.out.display(),
        bytes as f64 / 1e6,
        written.len() as f64 * 60.0 / wall.max(1e-9),
        labels[0],
        labels[1],
        labels[2]
    );
    if !left_out.is_empty() {
        let list: Vec<String> = left_out.iter().map(|(c, n)| format!("{c} {n}")).collect();
        println!("left out (not a Car, Cyc or Ped): {}", list.join(", "));
    }
    Ok(())
}
