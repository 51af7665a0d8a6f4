//! Where a run's logs come from: simulated sources (simulated on first use) and directories
//! of recorded logs, split into training and validation logs.

use std::path::{Path, PathBuf};

use stalefusion_sim::config::SimConfig;
use stalefusion_sim::dataset::{segment_paths, simulate_dataset};

use crate::config::DataSection;
use crate::error::RunError;

/// The logs of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Logs {
    /// Training logs.
    pub train: Vec<PathBuf>,
    /// Validation logs.
    pub val: Vec<PathBuf>,
    /// Calibration logs (held out of training; thresholds are chosen on them).
    pub calib: Vec<PathBuf>,
    /// Remarks for the user (e.g. a single log used for both).
    pub notes: Vec<String>,
}

/// Every `.mcap` file in `path` (a directory, sorted by name) or `path` itself.
pub fn expand(path: &Path) -> Result<Vec<PathBuf>, RunError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let entries = std::fs::read_dir(path).map_err(|source| RunError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut out: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    out.sort();
    if out.is_empty() {
        return Err(RunError::Data(format!(
            "{} holds no .mcap logs",
            path.display()
        )));
    }
    Ok(out)
}

/// Resolves the sources of `data`, simulating what is missing (`progress(done_s, total_s)`
/// reports simulated seconds), and splits them: sorted by path, every `val_every`-th log is a
/// validation log, and every `calib_every`-th of the others a calibration log.
pub fn resolve(data: &DataSection, progress: &(dyn Fn(f64, f64) + Sync)) -> Result<Logs, RunError> {
    let mut all = Vec::new();
    for source in &data.sim {
        let mut cfg = SimConfig::load(&source.config)?;
        if let Some(n) = source.segments {
            cfg.segments = n;
        }
        simulate_dataset(&cfg, &source.dir, false, 0, progress)?;
        all.extend(segment_paths(&cfg, &source.dir));
    }
    for path in &data.logs {
        all.extend(expand(path)?);
    }
    all.sort();
    all.dedup();
    split(all, data.val_every, data.calib_every)
}

/// Splits sorted logs: log `i` (counting from 1) is validation when `i % val_every == 0`;
/// of the others, the `j`-th is calibration when `calib_every > 0` and
/// `j % calib_every == 0`, as long as a training log is left.
pub fn split(all: Vec<PathBuf>, val_every: usize, calib_every: usize) -> Result<Logs, RunError> {
    let mut notes = Vec::new();
    match all.len() {
        0 => return Err(RunError::Data("no logs".into())),
        1 => {
            notes.push(format!(
                "only one log ({}): it is used for both training and validation",
                all[0].display()
            ));
            return Ok(Logs {
                train: all.clone(),
                val: all,
                calib: Vec::new(),
                notes,
            });
        }
        _ => {}
    }
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (i, p) in all.into_iter().enumerate() {
        if (i + 1) % val_every.max(2) == 0 {
            val.push(p);
        } else {
            train.push(p);
        }
    }
    if val.is_empty() {
        // Fewer logs than val_every: the last one validates.
        if let Some(p) = train.pop() {
            notes.push(format!(
                "fewer logs than data.val_every: the last log ({}) is the validation log",
                p.display()
            ));
            val.push(p);
        }
    }
    let mut calib = Vec::new();
    if calib_every > 0 {
        let mut kept = Vec::with_capacity(train.len());
        for (j, p) in train.into_iter().enumerate() {
            if (j + 1) % calib_every == 0 {
                calib.push(p);
            } else {
                kept.push(p);
            }
        }
        train = kept;
        if train.is_empty()
            && let Some(p) = calib.pop()
        {
            train.push(p);
        }
        if calib.is_empty() {
            notes.push(format!(
                "data.calib_every = {calib_every} leaves no calibration log: too few logs"
            ));
        }
    }
    Ok(Logs {
        train,
        val,
        calib,
        notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logs(n: usize) -> Vec<PathBuf> {
        (0..n)
            .map(|i| PathBuf::from(format!("s_{i:02}.mcap")))
            .collect()
    }

    #[test]
    fn every_nth_log_validates() {
        let l = split(logs(10), 5, 0).expect("split");
        assert_eq!(
            l.val,
            vec![PathBuf::from("s_04.mcap"), PathBuf::from("s_09.mcap")]
        );
        assert_eq!(l.train.len(), 8);
        let l = split(logs(3), 5, 0).expect("split");
        assert_eq!(l.val, vec![PathBuf::from("s_02.mcap")]);
        assert_eq!(l.train.len(), 2);
        assert_eq!(l.notes.len(), 1);
        let l = split(logs(1), 5, 0).expect("split");
        assert_eq!(l.train, l.val);
        assert!(split(Vec::new(), 5, 0).is_err());
        assert!(l.calib.is_empty());
    }

    #[test]
    fn every_nth_other_log_calibrates_and_is_not_trained_on() {
        // 10 logs: s_04, s_09 validate; of the other 8, the 4th and 8th calibrate.
        let l = split(logs(10), 5, 4).expect("split");
        assert_eq!(
            l.calib,
            vec![PathBuf::from("s_03.mcap"), PathBuf::from("s_08.mcap")]
        );
        assert_eq!(l.train.len(), 6);
        assert!(
            l.train
                .iter()
                .all(|p| !l.calib.contains(p) && !l.val.contains(p))
        );
        // Never the last training log: 3 logs, 2 for training at most, one stays.
        let l = split(logs(3), 5, 1).expect("split");
        assert_eq!((l.train.len(), l.calib.len()), (1, 1));
        // Too few logs for a calibration log: a note says so.
        let l = split(logs(2), 5, 4).expect("split");
        assert!(l.calib.is_empty());
        assert!(
            l.notes.iter().any(|n| n.contains("calib_every")),
            "{:?}",
            l.notes
        );
    }
}
