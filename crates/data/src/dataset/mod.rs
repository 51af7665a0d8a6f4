//! A dataset over many logs and the assembly of one sample per (log, LiDAR sweep, camera).
//!
//! The dataset keeps, per log, only what it needs to choose messages (sensor names,
//! extrinsics, camera models, the primary LiDAR's sweep times, and, once the log is first
//! sampled, the ego pose track); the logs themselves are opened on demand through a bounded
//! LRU of memory-mapped readers ([`Dataset::with_open_readers`]).

mod assemble;
mod open_log;
mod scan;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use stalefusion_logs::{LogError, LogReader};

use crate::config::SampleConfig;
use crate::error::{DataError, Result};
use crate::sample::{Sample, SampleKey};
use open_log::{Readers, lock};
use scan::{LogMeta, scan_log};

/// How many logs a dataset keeps open by default. An open log costs its index, a few
/// decompressed chunks and its decoded radar scans (a few MB for a 20 s segment), not the
/// file.
pub const DEFAULT_OPEN_READERS: usize = 32;

/// Samples over many logs: one per (log, primary-LiDAR sweep, camera) that the configured
/// mode can assemble.
pub struct Dataset {
    cfg: SampleConfig,
    logs: Vec<LogMeta>,
    keys: Vec<SampleKey>,
    report: Vec<String>,
    damage: Mutex<Vec<String>>,
    readers: Readers,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("mode", &self.cfg.mode.name())
            .field("logs", &self.logs.len())
            .field("samples", &self.keys.len())
            .finish_non_exhaustive()
    }
}

impl Dataset {
    /// Opens a dataset over `paths` (one log per segment). Logs that cannot be read, or that
    /// lack what every sample needs (a LiDAR, a camera with calibration and extrinsic, ego
    /// poses), are left out and listed in [`Dataset::report`]. Fails when no sample is left,
    /// saying why for every log.
    pub fn open<P: AsRef<Path> + Sync>(paths: &[P], cfg: SampleConfig) -> Result<Self> {
        cfg.validate().map_err(DataError::Config)?;
        if paths.is_empty() {
            return Err(DataError::EmptyDataset("no logs given".into()));
        }
        let mut logs = Vec::new();
        let mut keys = Vec::new();
        let mut report = Vec::new();
        let mut damage = Vec::new();
        // Logs are scanned in parallel (opening a cold log waits on the disk), then taken in
        // order.
        let scanned: Vec<_> = paths
            .par_iter()
            .map(|p| scan_log(p.as_ref(), &cfg))
            .collect();
        for (p, result) in paths.iter().zip(scanned) {
            let path = p.as_ref();
            match result {
                Ok((meta, k, notes)) => {
                    for n in notes {
                        if n.contains("byte offset") {
                            damage.push(n.clone());
                        }
                        report.push(format!("{}: {n}", path.display()));
                    }
                    if k.is_empty() {
                        report.push(format!("{}: no samples", path.display()));
                        continue;
                    }
                    let log = logs.len() as u32;
                    keys.extend(k.into_iter().map(|(sweep, camera)| SampleKey {
                        log,
                        sweep,
                        camera,
                    }));
                    logs.push(meta);
                }
                Err(reason) => report.push(format!("{}: left out: {reason}", path.display())),
            }
        }
        if keys.is_empty() {
            return Err(DataError::EmptyDataset(format!(
                "none of the {} logs yields a sample in mode {}:\n  {}",
                paths.len(),
                cfg.mode.name(),
                report.join("\n  ")
            )));
        }
        Ok(Self {
            cfg,
            logs,
            keys,
            report,
            damage: Mutex::new(damage),
            readers: Readers {
                capacity: DEFAULT_OPEN_READERS,
                open: Mutex::new(VecDeque::new()),
                opened: AtomicUsize::new(0),
            },
        })
    }

    /// Opens a dataset over every `*.mcap` file in `dir` (sorted by name).
    pub fn open_dir(dir: &Path, cfg: SampleConfig) -> Result<Self> {
        let rd = std::fs::read_dir(dir)
            .map_err(|e| DataError::EmptyDataset(format!("cannot list {}: {e}", dir.display())))?;
        let mut paths: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        paths.sort();
        if paths.is_empty() {
            return Err(DataError::EmptyDataset(format!(
                "no .mcap logs in {}",
                dir.display()
            )));
        }
        Self::open(&paths, cfg)
    }

    /// Keeps at most `n` logs open at once (default [`DEFAULT_OPEN_READERS`]).
    pub fn with_open_readers(mut self, n: usize) -> Self {
        self.readers.capacity = n.max(1);
        self
    }

    /// The config samples are assembled with.
    pub fn config(&self) -> &SampleConfig {
        &self.cfg
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Whether there are no samples (never true for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Every sample key, in dataset order (log, sweep, camera).
    pub fn keys(&self) -> &[SampleKey] {
        &self.keys
    }

    /// The key of sample `index`.
    pub fn key(&self, index: usize) -> Result<SampleKey> {
        self.keys.get(index).copied().ok_or(DataError::OutOfRange {
            index,
            len: self.keys.len(),
        })
    }

    /// The logs that contribute samples, in key order (`SampleKey::log` indexes this).
    pub fn logs(&self) -> Vec<&Path> {
        self.logs.iter().map(|l| l.path.as_path()).collect()
    }

    /// The camera names of log `log` (`SampleKey::camera` indexes this).
    pub fn cameras(&self, log: u32) -> Vec<&str> {
        self.logs
            .get(log as usize)
            .map(|l| l.cameras.iter().map(|c| c.name.as_str()).collect())
            .unwrap_or_default()
    }

    /// Notes from opening: logs left out and why, sensors left out, damage found, pairs that
    /// the mode cannot assemble.
    pub fn report(&self) -> &[String] {
        &self.report
    }

    /// Every damaged record found so far (at open and while assembling samples), each naming
    /// the file and byte offset.
    pub fn damage(&self) -> Vec<String> {
        lock(&self.damage).clone()
    }

    /// How many times a log has been opened (the LRU reopens evicted logs).
    pub fn readers_opened(&self) -> usize {
        self.readers.opened.load(Ordering::Relaxed)
    }

    /// Sample `index` with its random stream seeded by `(seed, epoch, index)`
    /// ([`crate::sample_seed`]): the same sample whatever the order or thread it is made in.
    pub fn sample_at(&self, index: usize, seed: u64, epoch: u64) -> Result<Sample> {
        let key = self.key(index)?;
        let mut rng = ChaCha8Rng::seed_from_u64(crate::loader::sample_seed(seed, epoch, index));
        self.sample(key, &mut rng)
    }

    fn note_damage(&self, reader: &LogReader) {
        let found = reader.damage();
        if found.is_empty() {
            return;
        }
        let mut d = lock(&self.damage);
        for x in found {
            let s = x.to_string();
            if !d.contains(&s) {
                d.push(s);
            }
        }
    }

    fn log_err(&self, reader: &LogReader, e: LogError) -> DataError {
        self.note_damage(reader);
        DataError::Log(e)
    }
}

#[cfg(test)]
mod tests {
    use super::scan::{median_gap, shift};

    #[test]
    fn shift_saturates_and_rounds() {
        assert_eq!(shift(1_000_000_000, -0.1), 900_000_000);
        assert_eq!(shift(5, -1.0), 0);
        assert_eq!(shift(100, 0.000_000_01), 110);
    }

    #[test]
    fn median_gap_ignores_duplicates() {
        assert_eq!(median_gap(&[0, 100, 100, 200, 300]), Some(100));
        assert_eq!(median_gap(&[5]), None);
    }
}
