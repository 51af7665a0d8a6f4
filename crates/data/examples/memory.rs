//! Peak memory of a loader over many segments (the issue's "100-segment dataset").
//!
//! ```text
//! cargo run --release -p stalefusion-data --example memory -- <dir> [--generate N] [--seconds S]
//!     [--batches B] [--workers W] [--open-readers R] [--log-window L]
//! ```
//!
//! With `--generate N` it first writes N synthetic default-rig segments of S seconds (default
//! 20) into `<dir>` (skipping files that exist); then it opens every `*.mcap` in `<dir>`, runs
//! B batches of 8 shuffled `augmented` samples (default: one epoch) and prints the resident
//! memory: `VmHWM` (peak resident, including mapped file pages, which the kernel can drop), and
//! the peak of `RssAnon` (heap: indexes, decoded data, caches) sampled after every batch.

#[path = "../benches/rig/mod.rs"]
mod rig;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use stalefusion_data::{Dataset, Loader, LoaderConfig, Mode, SampleConfig};

fn status_kb(key: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(
        args.next()
            .ok_or("usage: memory <dir> [--generate N] ...")?,
    );
    let (mut generate, mut seconds, mut batches, mut workers, mut open_readers) = (
        0usize,
        20u64,
        usize::MAX,
        2usize,
        stalefusion_data::DEFAULT_OPEN_READERS,
    );
    let mut log_window = LoaderConfig::default().log_window;
    while let Some(a) = args.next() {
        let v: u64 = args.next().ok_or("missing value")?.parse()?;
        match a.as_str() {
            "--generate" => generate = v as usize,
            "--seconds" => seconds = v,
            "--batches" => batches = v as usize,
            "--workers" => workers = v as usize,
            "--open-readers" => open_readers = v as usize,
            "--log-window" => log_window = v as usize,
            other => return Err(format!("unknown option {other}").into()),
        }
    }
    std::fs::create_dir_all(&dir)?;
    let t = Instant::now();
    for i in 0..generate {
        let path = dir.join(format!("segment_{i:04}.mcap"));
        if !path.exists() {
            rig::write_log(&path, seconds * 10);
        }
    }
    if generate > 0 {
        eprintln!(
            "generated {generate} segments in {:.1} s",
            t.elapsed().as_secs_f64()
        );
    }
    let before = status_kb("RssAnon:");
    let t = Instant::now();
    let cfg = SampleConfig {
        mode: Mode::Augmented {
            p_s: 0.5,
            t_j: 0.1,
            radar_jitter: true,
        },
        ..SampleConfig::default()
    };
    let ds = Arc::new(Dataset::open_dir(&dir, cfg)?.with_open_readers(open_readers));
    let bytes: u64 = ds
        .logs()
        .iter()
        .filter_map(|p| std::fs::metadata(p).ok())
        .map(|m| m.len())
        .sum();
    eprintln!(
        "opened {} logs ({:.1} GB) with {} samples in {:.2} s; RssAnon {} -> {} MB",
        ds.logs().len(),
        bytes as f64 / 1e9,
        ds.len(),
        t.elapsed().as_secs_f64(),
        before / 1024,
        status_kb("RssAnon:") / 1024
    );
    let loader = Loader::new(
        ds.clone(),
        LoaderConfig {
            batch_size: 8,
            workers,
            log_window,
            ..LoaderConfig::default()
        },
        0,
    )?;
    let t = Instant::now();
    let (mut n, mut failed, mut peak_anon) = (0usize, 0usize, 0u64);
    for b in loader.take(batches) {
        n += b.samples.len();
        failed += b.failed.len();
        peak_anon = peak_anon.max(status_kb("RssAnon:"));
    }
    let wall = t.elapsed().as_secs_f64();
    println!(
        "{n} samples ({failed} failed) in {wall:.1} s = {:.0} samples/s with {workers} workers, \
         {} logs opened, at most {open_readers} open, log window {log_window}",
        n as f64 / wall,
        ds.readers_opened()
    );
    println!(
        "peak RssAnon {} MB; VmHWM {} MB (includes mapped log pages); RssFile now {} MB",
        peak_anon / 1024,
        status_kb("VmHWM:") / 1024,
        status_kb("RssFile:") / 1024
    );
    Ok(())
}
