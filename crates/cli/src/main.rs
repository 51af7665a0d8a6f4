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

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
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
