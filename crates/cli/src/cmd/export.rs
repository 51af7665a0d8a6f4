//! `stalefusion export`: write logs out in a public dataset's layout.

use std::path::PathBuf;

use anyhow::Result;
use stalefusion_import::nuscenes::{ExportOptions, export_logs};

/// Write logs (e.g. simulated ones) out in a public dataset's layout, so that the dataset's
/// own tools read them and `stalefusion import` reads them back.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    dataset: Dataset,
}

#[derive(clap::Subcommand)]
enum Dataset {
    /// A nuScenes dataroot (v1.0 schema): one scene per log, named by the file, with the
    /// primary LiDAR as LIDAR_TOP, every camera and radar, keyframes every few sweeps with the
    /// log's labels as annotations. Left out (the schema has no place for them): per-point
    /// LiDAR times, radar SNR and Doppler interval, rolling-shutter timing, arrival times.
    Nuscenes(NuscenesArgs),
}

#[derive(clap::Args)]
struct NuscenesArgs {
    /// Logs (.mcap files) or directories of them.
    #[arg(long, num_args = 1.., required = true)]
    logs: Vec<PathBuf>,
    /// The dataroot to write (`samples/`, `sweeps/`, `<version>/`).
    #[arg(long)]
    out: PathBuf,
    /// The table directory's name.
    #[arg(long, default_value = "v1.0-mini")]
    version: String,
    /// A keyframe every this many primary LiDAR sweeps (5: 2 Hz from 10 Hz, as nuScenes).
    #[arg(long, default_value_t = 5)]
    keyframe_every: usize,
}

pub fn run(args: Args) -> Result<()> {
    match args.dataset {
        Dataset::Nuscenes(a) => nuscenes(a),
    }
}

fn nuscenes(args: NuscenesArgs) -> Result<()> {
    let logs = crate::cmd::dataset::expand(&args.logs)?;
    let opts = ExportOptions {
        version: args.version,
        keyframe_every: args.keyframe_every,
    };
    let s = export_logs(&logs, &args.out, &opts)?;
    println!(
        "exported {} scene(s) into {}: {} keyframes, {} sensor readings, {} boxes",
        s.scenes,
        args.out.display(),
        s.samples,
        s.sample_data,
        s.annotations
    );
    Ok(())
}
