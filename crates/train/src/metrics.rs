//! `<out>/metrics.jsonl`: one JSON object per logged step.
//!
//! ```json
//! {"step":4,"lr":0.001,"loss":0.25,"terms":{"l1":0.2,"giou":0.05},"grad_norm":1.5,"samples_per_s":120.0,"wall_s":3.2}
//! ```
//!
//! `step` counts completed optimizer steps (the line of the first step has `step = 1`). A run
//! resumed from the checkpoint after step `k` first drops every line with `step > k`, so the
//! file ends up equal to an uninterrupted run's apart from the timing fields (`samples_per_s`,
//! `wall_s`).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use crate::error::TrainError;

/// File name of the metrics log inside the run directory.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// Completed optimizer steps after this one (1-based index of the step).
    pub step: u64,
    /// Scheduled learning rate of the step (before group factors).
    pub lr: f64,
    /// Total loss of the step.
    pub loss: f64,
    /// The task's named loss terms.
    #[serde(default)]
    pub terms: BTreeMap<String, f64>,
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// Training throughput since the previous line (timing: differs between runs).
    pub samples_per_s: f64,
    /// Seconds of training since the run began, over all invocations (timing).
    pub wall_s: f64,
}

/// An open metrics log, appending (and flushing) a line per record.
pub struct MetricsLog {
    path: PathBuf,
    file: fs::File,
}

impl MetricsLog {
    /// Starts an empty log in run directory `out` (truncating an old one).
    pub fn create(out: &Path) -> Result<Self, TrainError> {
        let path = out.join(METRICS_FILE);
        let file =
            fs::File::create(&path).map_err(|e| TrainError::io("cannot create", &path, e))?;
        Ok(Self { path, file })
    }

    /// Reopens the log of `out` for a run resuming after `step` completed steps: lines with a
    /// larger step (written after that checkpoint) and a torn last line are dropped.
    pub fn resume(out: &Path, step: u64) -> Result<Self, TrainError> {
        let path = out.join(METRICS_FILE);
        let kept: Vec<MetricsRecord> = if path.exists() {
            read(&path)?
                .into_iter()
                .filter(|r| r.step <= step)
                .collect()
        } else {
            Vec::new()
        };
        let tmp = out.join(format!(".{METRICS_FILE}.tmp"));
        {
            let mut text = String::new();
            for record in &kept {
                text.push_str(&line(&tmp, record)?);
            }
            fs::write(&tmp, text).map_err(|e| TrainError::io("cannot write", &tmp, e))?;
        }
        fs::rename(&tmp, &path).map_err(|e| TrainError::io("cannot rename", &tmp, e))?;
        let file = fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| TrainError::io("cannot open", &path, e))?;
        Ok(Self { path, file })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record and flushes it.
    pub fn append(&mut self, record: &MetricsRecord) -> Result<(), TrainError> {
        let text = line(&self.path, record)?;
        self.file
            .write_all(text.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|e| TrainError::io("cannot write", &self.path, e))
    }
}

fn line(path: &Path, record: &MetricsRecord) -> Result<String, TrainError> {
    let mut text = serde_json::to_string(record).map_err(|source| TrainError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    text.push('\n');
    Ok(text)
}

/// Reads a metrics log. A last line that does not parse (a write cut short by a kill) is
/// dropped; any other bad line is an error naming the file.
pub fn read(path: &Path) -> Result<Vec<MetricsRecord>, TrainError> {
    let file = fs::File::open(path).map_err(|e| TrainError::io("cannot open", path, e))?;
    let lines: Vec<String> = BufReader::new(file)
        .lines()
        .collect::<Result<_, _>>()
        .map_err(|e| TrainError::io("cannot read", path, e))?;
    let mut records = Vec::with_capacity(lines.len());
    let n = lines.len();
    for (i, text) in lines.iter().enumerate() {
        if text.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(text) {
            Ok(record) => records.push(record),
            Err(_) if i + 1 == n => break,
            Err(source) => {
                return Err(TrainError::Json {
                    path: path.to_path_buf(),
                    source,
                });
            }
        }
    }
    Ok(records)
}

/// The loss terms of every record summed by kind: a term `<part>/<kind>` (e.g. `aux0/giou`,
/// `dn/3d`) counts towards `<kind>`, a term without `/` is its own kind. Per kind, `(step,
/// sum)` in record order.
pub fn loss_by_kind(records: &[MetricsRecord]) -> BTreeMap<String, Vec<(u64, f64)>> {
    let mut kinds: BTreeMap<String, Vec<(u64, f64)>> = BTreeMap::new();
    for r in records {
        let mut sums: BTreeMap<&str, f64> = BTreeMap::new();
        for (name, value) in &r.terms {
            let kind = name.rsplit_once('/').map_or(name.as_str(), |(_, k)| k);
            *sums.entry(kind).or_default() += value;
        }
        for (kind, sum) in sums {
            kinds
                .entry(kind.to_string())
                .or_default()
                .push((r.step, sum));
        }
    }
    kinds
}

/// The centred moving average of `points` over `window` points (shrunk at the ends); a window
/// of 0 or 1 returns the points as they are.
pub fn moving_average(points: &[(u64, f64)], window: usize) -> Vec<(u64, f64)> {
    if window <= 1 {
        return points.to_vec();
    }
    let half = window / 2;
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(half);
            let hi = (i + half + 1).min(points.len());
            let mean = points[lo..hi].iter().map(|p| p.1).sum::<f64>() / (hi - lo) as f64;
            (points[i].0, mean)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terms_sum_by_kind_and_smooth() {
        let mut a = record(1);
        a.terms = BTreeMap::from([
            ("final/giou".to_string(), 1.0),
            ("aux0/giou".to_string(), 2.0),
            ("dn/3d".to_string(), 0.5),
            ("l1".to_string(), 4.0),
        ]);
        let mut b = record(2);
        b.terms = BTreeMap::from([("final/giou".to_string(), 0.25)]);
        let kinds = loss_by_kind(&[a, b]);
        assert_eq!(kinds["giou"], vec![(1, 3.0), (2, 0.25)]);
        assert_eq!(kinds["3d"], vec![(1, 0.5)]);
        assert_eq!(kinds["l1"], vec![(1, 4.0)]);
        let pts = [(1, 1.0), (2, 2.0), (3, 6.0), (4, 3.0)];
        assert_eq!(
            moving_average(&pts, 3),
            vec![(1, 1.5), (2, 3.0), (3, 11.0 / 3.0), (4, 4.5)]
        );
        assert_eq!(moving_average(&pts, 1), pts.to_vec());
    }

    fn record(step: u64) -> MetricsRecord {
        MetricsRecord {
            step,
            lr: 1e-3,
            loss: 1.0 / step as f64,
            terms: BTreeMap::from([("a".to_string(), 0.5)]),
            grad_norm: 2.0,
            samples_per_s: 10.0,
            wall_s: step as f64,
        }
    }

    #[test]
    fn resume_truncates_later_steps_and_torn_lines() {
        let out = tempfile::tempdir().unwrap();
        let mut log = MetricsLog::create(out.path()).unwrap();
        for s in 1..=6 {
            log.append(&record(s)).unwrap();
        }
        drop(log);
        // A kill in the middle of a write.
        let path = out.path().join(METRICS_FILE);
        let mut text = fs::read_to_string(&path).unwrap();
        text.push_str("{\"step\":7,\"lr\":0.0");
        fs::write(&path, text).unwrap();

        let mut log = MetricsLog::resume(out.path(), 4).unwrap();
        log.append(&record(5)).unwrap();
        let steps: Vec<u64> = read(&path).unwrap().iter().map(|r| r.step).collect();
        assert_eq!(steps, [1, 2, 3, 4, 5]);
        assert_eq!(read(&path).unwrap()[2], record(3));
    }

    #[test]
    fn a_bad_line_in_the_middle_is_an_error_naming_the_file() {
        let out = tempfile::tempdir().unwrap();
        let path = out.path().join(METRICS_FILE);
        fs::write(&path, "garbage\n{\"step\":1}\n").unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("metrics.jsonl"), "{e}");
    }
}
