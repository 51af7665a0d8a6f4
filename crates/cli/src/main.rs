//! `stalefusion`: simulate sensor logs, look at them, train, evaluate and run the detector.
//! Each subcommand lives in its own file under `cmd/` and only parses arguments and calls
//! library code.

use clap::{Parser, Subcommand};

mod cmd;
#[cfg(test)]
mod layers;

/// Camera + LiDAR + radar object detection that stays accurate when a sensor's data is stale.
#[derive(Parser)]
#[command(name = "stalefusion", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a dataset of sensor logs (one .mcap per segment) from a simulator config.
    Simulate(cmd::simulate::Args),
    /// Convert a public dataset (nuScenes) into logs, one .mcap per scene.
    Import(cmd::import::Args),
    /// Write logs out in a public dataset's layout (nuScenes), e.g. for its tools.
    Export(cmd::export::Args),
    /// Draw the histograms of T_C - T_L and T_R - T_L of a log as seen on the vehicle.
    Profile(cmd::profile::Args),
    /// Draw one camera image with LiDAR points and ground-truth boxes projected into it.
    Show(cmd::show::Args),
    /// Dataset tools: statistics of assembled samples per mode.
    Dataset(cmd::dataset::Args),
    /// Train a detector from a run config (simulating missing data first); resumable.
    Train(cmd::train::Args),
    /// Choose a trained model's per-class score thresholds on the calibration logs.
    Calibrate(cmd::calibrate::Args),
    /// Evaluate a trained model into the paper's precision / recall / F1 table.
    Eval(cmd::eval::Args),
    /// Draw a run's training curves (loss terms, learning rate, throughput) as a PNG.
    Plot(cmd::plot::Args),
    /// Run the detector over a log as on the vehicle and write the detections as a log.
    Infer(cmd::infer::Args),
    /// Benchmarks of whole stages (model presets: latency, throughput, GFLOP/s).
    Bench(cmd::bench::Args),
    /// Combine the metrics.json of several evaluations into one table.
    Table(cmd::report::TableArgs),
    /// Summarize a P_S sweep: F1 normalized by the P_S = 0 model, table and figure.
    SweepReport(cmd::report::SweepArgs),
}

/// Stack of the compute pool's threads: the command itself runs on one of them (below), so it
/// gets the main thread's usual 8 MiB and some margin.
const COMPUTE_STACK_BYTES: usize = 16 << 20;

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // The command runs on a thread of the pool the kernels' parallel loops use (one thread per
    // core, `RAYON_NUM_THREADS` overrides). Run from the main thread, a parallel loop would
    // block it and leave the work to the pool's own threads: one thread more than cores, whose
    // idle spinning then takes the core from the serial ops in between (Flex's element-wise ops
    // and matrix products). Inside the pool the caller works on its share itself: the `small`
    // training step takes about 0.83 of its time (docs/performance.md).
    in_compute_pool(|| run(cli))?
}

/// Runs `f` on a thread of a new compute pool (see [`main`]) and returns its result.
fn in_compute_pool<R: Send>(f: impl FnOnce() -> R + Send) -> anyhow::Result<R> {
    let pool = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("stalefusion-{i}"))
        .stack_size(COMPUTE_STACK_BYTES)
        .build()?;
    Ok(pool.install(f))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Simulate(args) => cmd::simulate::run(args),
        Command::Import(args) => cmd::import::run(args),
        Command::Export(args) => cmd::export::run(args),
        Command::Profile(args) => cmd::profile::run(args),
        Command::Show(args) => cmd::show::run(args),
        Command::Dataset(args) => cmd::dataset::run(args),
        Command::Train(args) => cmd::train::run(args),
        Command::Calibrate(args) => cmd::calibrate::run(args),
        Command::Eval(args) => cmd::eval::run(args),
        Command::Plot(args) => cmd::plot::run(args),
        Command::Infer(args) => cmd::infer::run(args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Table(args) => cmd::report::table(args),
        Command::SweepReport(args) => cmd::report::sweep(args),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// Recursion that keeps `depth` KiB of its own on the stack.
    fn deep(depth: usize) -> u64 {
        let page = std::hint::black_box([depth as u8; 1024]);
        if depth == 0 {
            return 0;
        }
        u64::from(page[depth % 1024]) + deep(depth - 1)
    }

    #[test]
    fn the_command_runs_on_a_pool_thread_with_the_main_threads_stack() {
        let (index, sum, depth) = in_compute_pool(|| {
            let sum: u64 = (0..1000u64).into_par_iter().map(|i| i * i).sum();
            // 4 MiB of frames or more: past a default thread's 2 MiB.
            (rayon::current_thread_index(), sum, deep(4 * 1024))
        })
        .expect("pool");
        assert!(index.is_some(), "not on a pool thread");
        assert_eq!(sum, (0..1000u64).map(|i| i * i).sum::<u64>());
        assert_eq!(depth, (1..=4 * 1024u64).map(|d| d % 256).sum::<u64>());
    }
}
