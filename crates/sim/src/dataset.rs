//! A simulated dataset: one log per segment in a directory, plus `dataset.toml` (the resolved
//! config). Simulation resumes: segments already present are kept, and a directory simulated
//! with another config is refused (only the number of segments may grow).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rayon::prelude::*;

use crate::config::SimConfig;
use crate::segment::{SegmentReport, SimError, segment_file_name, simulate_segment};

/// The resolved config file of a simulated dataset directory.
pub const DATASET_TOML: &str = "dataset.toml";

/// Why a dataset could not be simulated.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The directory holds logs of another config.
    #[error(
        "{dir} holds a dataset simulated with a different config ({toml}); use another \
         directory, or force every segment to be simulated again"
    )]
    OtherConfig {
        /// The directory.
        dir: PathBuf,
        /// Its `dataset.toml`.
        toml: PathBuf,
    },
    /// The config is invalid.
    #[error("invalid simulator settings: {0}")]
    Invalid(String),
    /// A segment failed.
    #[error("segment {index} ({path}): {source}")]
    Segment {
        /// Segment index.
        index: usize,
        /// Its file.
        path: PathBuf,
        /// Why.
        source: SimError,
    },
    /// File system error.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The worker pool could not start.
    #[error("cannot start worker threads: {0}")]
    Threads(String),
}

/// The segments of `cfg` that are still missing from `dir` (all of them with `force`).
pub fn missing_segments(cfg: &SimConfig, dir: &Path, force: bool) -> Vec<usize> {
    (0..cfg.segments)
        .filter(|&i| force || !dir.join(segment_file_name(i)).exists())
        .collect()
}

/// The log files of every segment of `cfg` in `dir`.
pub fn segment_paths(cfg: &SimConfig, dir: &Path) -> Vec<PathBuf> {
    (0..cfg.segments)
        .map(|i| dir.join(segment_file_name(i)))
        .collect()
}

/// Simulates the missing segments of `cfg` into `dir` on `jobs` threads (0: all cores),
/// calling `progress(simulated seconds done, simulated seconds to do)` as it goes. Returns
/// the reports of the segments simulated now (empty when all were present).
pub fn simulate_dataset(
    cfg: &SimConfig,
    dir: &Path,
    force: bool,
    jobs: usize,
    progress: &(dyn Fn(f64, f64) + Sync),
) -> Result<Vec<SegmentReport>, DatasetError> {
    cfg.validate().map_err(DatasetError::Invalid)?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DatasetError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let resolved =
        toml::to_string(cfg).map_err(|e| DatasetError::Invalid(format!("serializing: {e}")))?;
    let toml_path = dir.join(DATASET_TOML);
    let same_but_count = |previous: &str| {
        stalefusion_config::from_str::<SimConfig>(previous, &toml_path).is_ok_and(|p| {
            SimConfig {
                segments: cfg.segments,
                ..p
            } == *cfg
        })
    };
    let previous = std::fs::read_to_string(&toml_path).ok();
    if !force && previous.as_deref().is_some_and(|p| !same_but_count(p)) {
        return Err(DatasetError::OtherConfig {
            dir: dir.to_path_buf(),
            toml: toml_path,
        });
    }
    // Every run on this directory (a training beside an evaluation) comes through here: the
    // file is rewritten only when it changes, and then by a rename, so that no run reads it
    // half-written.
    if previous.as_deref() != Some(resolved.as_str()) {
        stalefusion_logs::atomic::write_atomic(&toml_path, resolved.as_bytes())
            .map_err(io(&toml_path))?;
    }
    let todo = missing_segments(cfg, dir, force);
    if todo.is_empty() {
        return Ok(Vec::new());
    }
    let total_s = todo.len() as f64 * cfg.duration_s;
    let done = Mutex::new(vec![0.0f64; todo.len()]);
    let update = |slot: usize, f: f64| {
        if let Ok(mut d) = done.lock() {
            d[slot] = f;
            progress(d.iter().sum::<f64>() * cfg.duration_s, total_s);
        }
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs)
        .build()
        .map_err(|e| DatasetError::Threads(e.to_string()))?;
    pool.install(|| {
        todo.par_iter()
            .enumerate()
            .map(|(slot, &index)| {
                let path = dir.join(segment_file_name(index));
                simulate_segment(cfg, index, &path, &|f| update(slot, f)).map_err(|source| {
                    DatasetError::Segment {
                        index,
                        path: path.clone(),
                        source,
                    }
                })
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> SimConfig {
        let mut cfg = SimConfig {
            duration_s: 0.4,
            segments: 2,
            seed: 2,
            ..SimConfig::default()
        };
        cfg.rig.cameras.truncate(1);
        cfg.rig.radars.truncate(1);
        cfg
    }

    #[test]
    fn resumes_grows_and_refuses_another_config() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = tiny();
        cfg.segments = 1;
        let first = simulate_dataset(&cfg, dir.path(), false, 1, &|_, _| {}).expect("sim");
        assert_eq!(first.len(), 1);
        let bytes = std::fs::read(dir.path().join(segment_file_name(0))).expect("log");
        // Growing: only the new segment is simulated; the first is kept as it was.
        cfg.segments = 2;
        let second = simulate_dataset(&cfg, dir.path(), false, 1, &|_, _| {}).expect("sim");
        assert_eq!(second.len(), 1);
        assert_eq!(second[0].path, dir.path().join(segment_file_name(1)));
        assert_eq!(
            std::fs::read(dir.path().join(segment_file_name(0))).expect("log"),
            bytes
        );
        assert!(missing_segments(&cfg, dir.path(), false).is_empty());
        // Another seed in the same directory is refused.
        cfg.seed = 3;
        let err = simulate_dataset(&cfg, dir.path(), false, 1, &|_, _| {}).unwrap_err();
        assert!(matches!(err, DatasetError::OtherConfig { .. }), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn runs_side_by_side_never_read_a_half_written_dataset_toml() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (one, two) = (
            SimConfig {
                segments: 1,
                ..tiny()
            },
            tiny(),
        );
        simulate_dataset(&two, dir.path(), false, 1, &|_, _| {}).expect("sim");
        let toml_path = dir.path().join(DATASET_TOML);
        // The same config again leaves the file alone.
        let inode = |p: &Path| {
            use std::os::unix::fs::MetadataExt;
            std::fs::metadata(p).expect("metadata").ino()
        };
        let before = inode(&toml_path);
        simulate_dataset(&two, dir.path(), false, 1, &|_, _| {}).expect("sim");
        assert_eq!(inode(&toml_path), before, "rewritten with the same content");
        // Two runs that keep rewriting it (their segment counts differ) and one that keeps
        // reading it: every read is one whole config. The first failure stops all three.
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = AtomicBool::new(false);
        let failures = Mutex::new(Vec::<String>::new());
        let fail = |why: String| {
            stop.store(true, Ordering::Relaxed);
            failures.lock().expect("lock").push(why);
        };
        std::thread::scope(|s| {
            for cfg in [&one, &two] {
                let (stop, fail, dir) = (&stop, &fail, dir.path());
                s.spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        if let Err(e) = simulate_dataset(cfg, dir, false, 1, &|_, _| {}) {
                            fail(format!("a run failed: {e}"));
                        }
                    }
                });
            }
            for _ in 0..2000 {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let read = std::fs::read_to_string(&toml_path)
                    .map_err(|e| e.to_string())
                    .and_then(|text| {
                        stalefusion_config::from_str::<SimConfig>(&text, &toml_path)
                            .map_err(|e| format!("{e}: {text:?}"))
                    });
                match read {
                    Ok(read) if read == one || read == two => {}
                    Ok(read) => fail(format!("read another config: {read:?}")),
                    Err(e) => fail(format!("read a broken file: {e}")),
                }
            }
            stop.store(true, Ordering::Relaxed);
        });
        let failures = failures.into_inner().expect("lock");
        assert!(failures.is_empty(), "{failures:#?}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "temporary files left: {left:?}");
    }
}
