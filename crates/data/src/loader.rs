//! Batches of samples in a seeded shuffled order, assembled in parallel ahead of use.
//!
//! Determinism: the order of an epoch is a shuffle seeded by `(seed, epoch)`, and every sample
//! draws its random choices from its own stream seeded by `(seed, epoch, sample index)`
//! ([`sample_seed`]), so the batches are the same for any number of workers.

use stalefusion_config::seed::splitmix64;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

use rand::RngExt;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::dataset::Dataset;
use crate::error::{DataError, Result};
use crate::sample::{Sample, SampleKey};

/// How a [`Loader`] batches and schedules.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoaderConfig {
    /// Samples per batch.
    pub batch_size: usize,
    /// Shuffle the order every epoch (seeded); otherwise dataset order.
    pub shuffle: bool,
    /// Shuffle this many logs at a time: the epoch visits the logs in a shuffled order, in
    /// windows of `log_window` logs, and shuffles all samples of a window. It keeps the logs
    /// in use few (each is opened about once per epoch when the dataset keeps at least this
    /// many open, see [`Dataset::with_open_readers`]); 0 shuffles across all logs at once.
    pub log_window: usize,
    /// The dataset seed: with the epoch and the sample index it seeds every random choice.
    pub seed: u64,
    /// Worker threads assembling samples; 0 assembles in the calling thread, on demand.
    pub workers: usize,
    /// Batches assembled ahead of the consumer (with workers > 0).
    pub prefetch: usize,
    /// Leave out the last batch when it is smaller than `batch_size`.
    pub drop_last: bool,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        Self {
            batch_size: 8,
            shuffle: true,
            log_window: 16,
            seed: 0,
            workers: 2,
            prefetch: 2,
            drop_last: false,
        }
    }
}

/// A batch: the samples that assembled, in order, and the ones that failed.
#[derive(Debug)]
pub struct Batch {
    /// Position of the batch in the epoch.
    pub index: usize,
    /// The epoch.
    pub epoch: u64,
    /// Dataset index of every sample in `samples`.
    pub indices: Vec<usize>,
    /// The samples.
    pub samples: Vec<Sample>,
    /// Samples that could not be assembled: dataset index and why (e.g. a damaged message).
    pub failed: Vec<(usize, String)>,
}

/// The seed of the random stream of sample `index` in `epoch` of a dataset seeded `seed`.
pub fn sample_seed(seed: u64, epoch: u64, index: usize) -> u64 {
    splitmix64(splitmix64(splitmix64(seed) ^ epoch) ^ index as u64)
}

fn shuffle_in_place<T>(v: &mut [T], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.random_range(0..=i);
        v.swap(i, j);
    }
}

fn order_rng(seed: u64, epoch: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix64(seed ^ 0x5EED_0F0D) ^ splitmix64(epoch))
}

/// The sample order of `epoch`: `0..len`, shuffled by a stream seeded from `(seed, epoch)`.
pub fn epoch_order(len: usize, seed: u64, epoch: u64, shuffle: bool) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    if shuffle {
        shuffle_in_place(&mut order, &mut order_rng(seed, epoch));
    }
    order
}

/// The sample order of `epoch` visiting logs `window` at a time: the logs (`SampleKey::log`
/// of `keys`) in a seeded shuffled order, and within each window of `window` logs all their
/// samples shuffled. `window` 0 (or at least the number of logs) is [`epoch_order`].
pub fn epoch_order_windowed(
    keys: &[SampleKey],
    seed: u64,
    epoch: u64,
    window: usize,
) -> Vec<usize> {
    let mut logs: Vec<u32> = keys.iter().map(|k| k.log).collect();
    logs.sort_unstable();
    logs.dedup();
    if window == 0 || window >= logs.len() {
        return epoch_order(keys.len(), seed, epoch, true);
    }
    let mut rng = order_rng(seed, epoch);
    shuffle_in_place(&mut logs, &mut rng);
    let mut by_log: std::collections::HashMap<u32, Vec<usize>> = Default::default();
    for (i, k) in keys.iter().enumerate() {
        by_log.entry(k.log).or_default().push(i);
    }
    let mut order = Vec::with_capacity(keys.len());
    for w in logs.chunks(window) {
        let start = order.len();
        for l in w {
            order.extend_from_slice(by_log.get(l).map_or(&[][..], |v| v.as_slice()));
        }
        shuffle_in_place(&mut order[start..], &mut rng);
    }
    order
}

fn assemble(dataset: &Dataset, seed: u64, epoch: u64, index: usize, ids: &[usize]) -> Batch {
    let results: Vec<Result<Sample>> = ids
        .par_iter()
        .map(|&i| dataset.sample_at(i, seed, epoch))
        .collect();
    collect(index, epoch, ids, results)
}

fn assemble_here(dataset: &Dataset, seed: u64, epoch: u64, index: usize, ids: &[usize]) -> Batch {
    let results: Vec<Result<Sample>> = ids
        .iter()
        .map(|&i| dataset.sample_at(i, seed, epoch))
        .collect();
    collect(index, epoch, ids, results)
}

fn collect(index: usize, epoch: u64, ids: &[usize], results: Vec<Result<Sample>>) -> Batch {
    let mut b = Batch {
        index,
        epoch,
        indices: Vec::new(),
        samples: Vec::new(),
        failed: Vec::new(),
    };
    for (&i, r) in ids.iter().zip(results) {
        match r {
            Ok(s) => {
                b.indices.push(i);
                b.samples.push(s);
            }
            Err(e) => b.failed.push((i, e.to_string())),
        }
    }
    b
}

/// An iterator over the batches of one epoch.
pub struct Loader {
    dataset: Arc<Dataset>,
    cfg: LoaderConfig,
    epoch: u64,
    batches: Vec<Vec<usize>>,
    next: usize,
    rx: Option<Receiver<Batch>>,
    worker: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Loader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Loader")
            .field("epoch", &self.epoch)
            .field("batches", &self.batches.len())
            .field("next", &self.next)
            .finish_non_exhaustive()
    }
}

impl Loader {
    /// The batches of `epoch`. With `workers > 0` a background thread assembles up to
    /// `prefetch` batches ahead, each batch's samples in parallel on `workers` threads.
    pub fn new(dataset: Arc<Dataset>, cfg: LoaderConfig, epoch: u64) -> Result<Self> {
        Self::starting_at(dataset, cfg, epoch, 0)
    }

    /// The batches of `epoch` from batch `first` on (a resumed run continues mid-epoch with
    /// exactly the batches an uninterrupted run would have seen).
    pub fn starting_at(
        dataset: Arc<Dataset>,
        cfg: LoaderConfig,
        epoch: u64,
        first: usize,
    ) -> Result<Self> {
        if cfg.batch_size == 0 {
            return Err(DataError::Config("loader batch_size must be >= 1".into()));
        }
        let order = if cfg.shuffle {
            epoch_order_windowed(dataset.keys(), cfg.seed, epoch, cfg.log_window)
        } else {
            epoch_order(dataset.len(), cfg.seed, epoch, false)
        };
        let mut batches: Vec<Vec<usize>> = order
            .chunks(cfg.batch_size)
            .map(<[usize]>::to_vec)
            .collect();
        if cfg.drop_last && batches.last().is_some_and(|b| b.len() < cfg.batch_size) {
            batches.pop();
        }
        let first = first.min(batches.len());
        let mut loader = Self {
            dataset,
            cfg,
            epoch,
            batches,
            next: first,
            rx: None,
            worker: None,
        };
        if loader.cfg.workers > 0 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(loader.cfg.workers)
                .thread_name(|i| format!("stalefusion-data-{i}"))
                .build()
                .map_err(|e| DataError::Config(format!("cannot start loader workers: {e}")))?;
            let (tx, rx): (SyncSender<Batch>, Receiver<Batch>) =
                sync_channel(loader.cfg.prefetch.max(1));
            let dataset = loader.dataset.clone();
            let batches = loader.batches.clone();
            let (seed, epoch) = (loader.cfg.seed, epoch);
            let handle = std::thread::Builder::new()
                .name("stalefusion-data-loader".into())
                .spawn(move || {
                    for (i, ids) in batches.iter().enumerate().skip(first) {
                        let b = pool.install(|| assemble(&dataset, seed, epoch, i, ids));
                        if tx.send(b).is_err() {
                            return; // the loader was dropped
                        }
                    }
                })
                .map_err(|e| DataError::Config(format!("cannot start the loader thread: {e}")))?;
            loader.rx = Some(rx);
            loader.worker = Some(handle);
        }
        Ok(loader)
    }

    /// Number of batches in the epoch.
    pub fn num_batches(&self) -> usize {
        self.batches.len()
    }

    /// The epoch.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }
}

impl Iterator for Loader {
    type Item = Batch;

    fn next(&mut self) -> Option<Batch> {
        if self.next >= self.batches.len() {
            return None;
        }
        let b = match &self.rx {
            Some(rx) => rx.recv().ok()?,
            None => assemble_here(
                &self.dataset,
                self.cfg.seed,
                self.epoch,
                self.next,
                &self.batches[self.next],
            ),
        };
        self.next += 1;
        Some(b)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let n = self.batches.len() - self.next;
        (n, Some(n))
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Closing the channel stops the producer after its current batch.
        self.rx = None;
        if let Some(h) = self.worker.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orders_are_permutations_and_seeded() {
        let a = epoch_order(100, 7, 0, true);
        let mut sorted = a.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..100).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(100, 7, 0, true));
        assert_ne!(a, epoch_order(100, 7, 1, true));
        assert_ne!(a, epoch_order(100, 8, 0, true));
        assert_eq!(epoch_order(5, 7, 3, false), vec![0, 1, 2, 3, 4]);
        assert_ne!(sample_seed(1, 0, 5), sample_seed(1, 0, 6));
        assert_ne!(sample_seed(1, 0, 5), sample_seed(1, 1, 5));
    }

    #[test]
    fn windowed_orders_visit_few_logs_at_a_time() {
        let keys: Vec<SampleKey> = (0..10u32)
            .flat_map(|log| {
                (0..7u32).map(move |sweep| SampleKey {
                    log,
                    sweep,
                    camera: 0,
                })
            })
            .collect();
        let order = epoch_order_windowed(&keys, 3, 0, 3);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..70).collect::<Vec<_>>());
        assert_eq!(order, epoch_order_windowed(&keys, 3, 0, 3));
        assert_ne!(order, epoch_order_windowed(&keys, 3, 1, 3));
        // Windows of 3 logs (21 samples), the last of 1 log.
        for (w, chunk) in order.chunks(21).enumerate() {
            let mut logs: Vec<u32> = chunk.iter().map(|&i| keys[i].log).collect();
            logs.sort_unstable();
            logs.dedup();
            assert_eq!(logs.len(), if w < 3 { 3 } else { 1 });
        }
        // Samples are mixed within a window, not log after log.
        assert!(
            order[..21]
                .windows(2)
                .any(|p| keys[p[0]].log != keys[p[1]].log)
        );
        assert_eq!(
            epoch_order_windowed(&keys, 3, 0, 0),
            epoch_order(70, 3, 0, true)
        );
    }
}
