//! Result records and their files: CSV, JSON and the paper's Table 1 as Markdown.
//!
//! CSV columns, in this order (one row per set × model × class):
//! `set,model,class,precision,recall,f1,ap,tp,fp,fn,n_gt,score_threshold,criterion,f1_lo,f1_hi`
//! (`f1_lo` / `f1_hi`: the 95 % bootstrap interval of F1 over frames, empty without ground
//! truth; files without these two columns, written before they existed, still read).
//! Ratios are written as fractions in `[0, 1]` with the shortest text that reads back exactly;
//! fields holding a comma, quote or line break are quoted (RFC 4180). Both writers are atomic:
//! they write `<path>.tmp` and rename it to `path` (creating missing parent folders).

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stalefusion_geom::Class;

use crate::error::EvalError;

/// One class's metrics for one validation set and model: a row of the result files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// The validation set (e.g. `synchronized`, `camera-stale-100ms`).
    pub set: String,
    /// The model (e.g. `baseline`, `augmented`).
    pub model: String,
    /// The class.
    pub class: Class,
    /// `tp / (tp + fp)`, 0 when undefined.
    pub precision: f64,
    /// `tp / n_gt`, 0 when undefined.
    pub recall: f64,
    /// Harmonic mean of precision and recall, 0 when undefined.
    pub f1: f64,
    /// All-point interpolated average precision over all scores.
    pub ap: f64,
    /// True positives at the threshold.
    pub tp: usize,
    /// False positives at the threshold.
    pub fp: usize,
    /// False negatives at the threshold.
    pub r#fn: usize,
    /// Non-ignored ground-truth boxes.
    pub n_gt: usize,
    /// Detections with `score >= score_threshold` were counted.
    pub score_threshold: f32,
    /// The match criterion's name ([`crate::MatchCriterion::name`]).
    pub criterion: String,
    /// Lower end of the 95 % bootstrap interval of `f1` over frames (none without ground
    /// truth, or in records written before intervals existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f1_lo: Option<f64>,
    /// Upper end of that interval.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub f1_hi: Option<f64>,
}

/// The CSV header, one name per [`EvalRecord`] field in order.
pub const CSV_COLUMNS: [&str; 15] = [
    "set",
    "model",
    "class",
    "precision",
    "recall",
    "f1",
    "ap",
    "tp",
    "fp",
    "fn",
    "n_gt",
    "score_threshold",
    "criterion",
    "f1_lo",
    "f1_hi",
];

/// The columns of files written before the F1 interval existed.
const LEGACY_COLUMNS: usize = 13;

/// Writes `records` as CSV (header + one row each), atomically.
pub fn write_csv(path: &Path, records: &[EvalRecord]) -> Result<(), EvalError> {
    let mut text = CSV_COLUMNS.join(",");
    text.push('\n');
    for r in records {
        let fields = [
            csv_field(&r.set),
            csv_field(&r.model),
            r.class.name().to_string(),
            r.precision.to_string(),
            r.recall.to_string(),
            r.f1.to_string(),
            r.ap.to_string(),
            r.tp.to_string(),
            r.fp.to_string(),
            r.r#fn.to_string(),
            r.n_gt.to_string(),
            r.score_threshold.to_string(),
            csv_field(&r.criterion),
            r.f1_lo.map_or_else(String::new, |v| v.to_string()),
            r.f1_hi.map_or_else(String::new, |v| v.to_string()),
        ];
        text.push_str(&fields.join(","));
        text.push('\n');
    }
    write_atomic(path, text.as_bytes())
}

/// Reads a file written by [`write_csv`].
pub fn read_csv(path: &Path) -> Result<Vec<EvalRecord>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let err = |line: usize, message: String| EvalError::Csv {
        path: path.to_path_buf(),
        line,
        message,
    };
    let rows = parse_csv(&text).map_err(|(line, m)| err(line, m))?;
    let mut rows = rows.into_iter();
    let columns = match rows.next() {
        Some((_, header)) if header == CSV_COLUMNS => CSV_COLUMNS.len(),
        Some((_, header)) if header == CSV_COLUMNS[..LEGACY_COLUMNS] => LEGACY_COLUMNS,
        Some((line, header)) => {
            return Err(err(
                line,
                format!(
                    "expected header `{}`, got `{}`",
                    CSV_COLUMNS.join(","),
                    header.join(",")
                ),
            ));
        }
        None => return Err(err(1, "empty file, expected a header".to_string())),
    };
    rows.map(|(line, f)| {
        if f.len() != columns {
            return Err(err(
                line,
                format!("expected {columns} fields, got {}", f.len()),
            ));
        }
        let num = |i: usize| -> Result<f64, EvalError> {
            f[i].parse()
                .map_err(|e| err(line, format!("column `{}`: {e}", CSV_COLUMNS[i])))
        };
        // An interval end: absent in legacy files, empty without ground truth.
        let bound = |i: usize| -> Result<Option<f64>, EvalError> {
            match f.get(i).map(String::as_str) {
                None | Some("") => Ok(None),
                Some(_) => num(i).map(Some),
            }
        };
        let count = |i: usize| -> Result<usize, EvalError> {
            f[i].parse()
                .map_err(|e| err(line, format!("column `{}`: {e}", CSV_COLUMNS[i])))
        };
        Ok(EvalRecord {
            set: f[0].clone(),
            model: f[1].clone(),
            class: Class::from_name(&f[2])
                .ok_or_else(|| err(line, format!("column `class`: unknown class `{}`", f[2])))?,
            precision: num(3)?,
            recall: num(4)?,
            f1: num(5)?,
            ap: num(6)?,
            tp: count(7)?,
            fp: count(8)?,
            r#fn: count(9)?,
            n_gt: count(10)?,
            score_threshold: f[11]
                .parse()
                .map_err(|e| err(line, format!("column `score_threshold`: {e}")))?,
            criterion: f[12].clone(),
            f1_lo: bound(13)?,
            f1_hi: bound(14)?,
        })
    })
    .collect()
}

/// Writes `records` as a pretty-printed JSON array of objects (keys as the CSV columns),
/// atomically.
pub fn write_json(path: &Path, records: &[EvalRecord]) -> Result<(), EvalError> {
    let mut bytes = serde_json::to_vec_pretty(records).map_err(|source| EvalError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)
}

/// Reads a file written by [`write_json`].
pub fn read_json(path: &Path) -> Result<Vec<EvalRecord>, EvalError> {
    let bytes = std::fs::read(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&bytes).map_err(|source| EvalError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// The order of the paper's table columns within each metric.
const TABLE_CLASSES: [Class; 3] = [Class::Cyc, Class::Car, Class::Ped];

/// The paper's Table 1 as Markdown: one row per (set, model) in order of first appearance,
/// columns precision, recall and F1 each for Cyc, Car, Ped (the paper's order), values as
/// percentages with one decimal (`22.8%`). As in the paper, the highest value of each column
/// is bold (all tied ones, compared as printed; only when there are two rows or more), and a
/// set's name is written only on the first of its consecutive rows (the paper's merged cell).
/// A missing class shows `-`, as do undefined values (precision without any counted detection,
/// recall and F1 without any object, F1 when neither exists); of duplicate (set, model, class)
/// records the last one counts.
/// A line under the table names the criteria and score thresholds of the records.
pub fn markdown_table(records: &[EvalRecord]) -> String {
    // Rows in order of first appearance; values[row][metric * 3 + column].
    let mut rows: Vec<(&str, &str)> = Vec::new();
    let mut values: Vec<[Option<f64>; 9]> = Vec::new();
    for r in records {
        let (row, col) = cell_of(r, &mut rows, &mut values, || [None; 9]);
        // Undefined values (no detections counted for precision; no objects for recall and
        // F1) print as `-` rather than a misleading 0 %.
        let defined = [r.tp + r.fp > 0, r.n_gt > 0, r.n_gt > 0 || r.tp + r.fp > 0];
        for (m, v) in [r.precision, r.recall, r.f1].into_iter().enumerate() {
            values[row][m * 3 + col] = defined[m].then_some(v);
        }
    }
    // Compare as printed: tenths of a percent.
    let printed = |v: f64| (v * 1000.0).round() as i64;
    let best: Vec<Option<i64>> = (0..9)
        .map(|c| {
            if rows.len() < 2 {
                return None;
            }
            values.iter().filter_map(|v| v[c].map(printed)).max()
        })
        .collect();

    let mut out = String::new();
    out.push_str("| Validation dataset | Model |");
    for metric in ["Precision", "Recall", "F1-score"] {
        for c in TABLE_CLASSES {
            let _ = write!(out, " {metric} {c} |");
        }
    }
    out.push_str("\n|:---|:---|");
    out.push_str(&"---:|".repeat(9));
    out.push('\n');
    for (i, ((set, model), v)) in rows.iter().zip(&values).enumerate() {
        let set_cell = if i > 0 && rows[i - 1].0 == *set {
            String::new()
        } else {
            md_escape(set)
        };
        let _ = write!(out, "| {set_cell} | {} |", md_escape(model));
        for (c, value) in v.iter().enumerate() {
            match value {
                Some(x) if best[c] == Some(printed(*x)) => {
                    let _ = write!(out, " **{:.1}%** |", x * 100.0);
                }
                Some(x) => {
                    let _ = write!(out, " {:.1}% |", x * 100.0);
                }
                None => out.push_str(" - |"),
            }
        }
        out.push('\n');
    }
    let criteria: BTreeSet<&str> = records.iter().map(|r| r.criterion.as_str()).collect();
    // One threshold for all: "score threshold: 0.3"; per class (calibrated): each class's.
    let per_class = |class: Option<Class>| {
        let mut t: Vec<f32> = records
            .iter()
            .filter(|r| class.is_none_or(|c| r.class == c))
            .map(|r| r.score_threshold)
            .collect();
        t.sort_by(f32::total_cmp);
        t.dedup();
        t.iter().map(f32::to_string).collect::<Vec<_>>().join("/")
    };
    if !records.is_empty() {
        let all = per_class(None);
        let thresholds = if all.contains('/') {
            let each: Vec<String> = Class::ALL
                .iter()
                .filter(|c| records.iter().any(|r| r.class == **c))
                .map(|c| format!("{} {}", c.name(), per_class(Some(*c))))
                .collect();
            format!("score thresholds: {}", each.join(", "))
        } else {
            format!("score threshold: {all}")
        };
        let _ = write!(
            out,
            "\nMatching: {}; {thresholds}.\n",
            criteria.into_iter().collect::<Vec<_>>().join(", "),
        );
    }
    out
}

/// F1 with its 95 % bootstrap interval over frames, as Markdown: one row per (set, model) in
/// order of first appearance, one column per class in the paper's order, cells
/// `22.5% (20.9-24.1)`; `-` where F1 is undefined (no objects), the value alone where a record
/// has no interval.
pub fn markdown_f1_intervals(records: &[EvalRecord]) -> String {
    let mut rows: Vec<(&str, &str)> = Vec::new();
    let mut cells: Vec<[String; 3]> = Vec::new();
    for r in records {
        let (row, col) = cell_of(r, &mut rows, &mut cells, || {
            std::array::from_fn(|_| "-".to_string())
        });
        cells[row][col] = match (r.n_gt > 0, r.f1_lo, r.f1_hi) {
            (false, ..) => "-".to_string(),
            (true, Some(lo), Some(hi)) => {
                format!("{:.1}% ({:.1}-{:.1})", r.f1 * 100.0, lo * 100.0, hi * 100.0)
            }
            (true, ..) => format!("{:.1}%", r.f1 * 100.0),
        };
    }
    let mut out = String::from("| Validation dataset | Model |");
    for c in TABLE_CLASSES {
        let _ = write!(out, " F1 {c} (95% CI) |");
    }
    out.push_str("\n|:---|:---|");
    out.push_str(&"---:|".repeat(3));
    out.push('\n');
    for ((set, model), row) in rows.iter().zip(&cells) {
        let _ = writeln!(
            out,
            "| {} | {} | {} |",
            md_escape(set),
            md_escape(model),
            row.join(" | ")
        );
    }
    out
}

/// The (row, class column) of `r` in a table with one row per (set, model) in order of first
/// appearance: a new row (`rows` and `values` grow, the values from `empty`) for a new pair.
fn cell_of<'a, T>(
    r: &'a EvalRecord,
    rows: &mut Vec<(&'a str, &'a str)>,
    values: &mut Vec<T>,
    empty: impl FnOnce() -> T,
) -> (usize, usize) {
    let key = (r.set.as_str(), r.model.as_str());
    let row = rows.iter().position(|k| *k == key).unwrap_or_else(|| {
        rows.push(key);
        values.push(empty());
        rows.len() - 1
    });
    let col = TABLE_CLASSES
        .iter()
        .position(|&c| c == r.class)
        .expect("every class is a table column");
    (row, col)
}

fn md_escape(s: &str) -> String {
    s.replace('|', "\\|")
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// One CSV record: the 1-based line it starts on and its fields.
type CsvRow = (usize, Vec<String>);

/// Splits CSV text into records. Empty lines are skipped. Errors: (line, message).
fn parse_csv(text: &str) -> Result<Vec<CsvRow>, (usize, String)> {
    let mut records = Vec::new();
    let mut fields: Vec<String> = Vec::new();
    let mut field = String::new();
    let mut in_quotes = false;
    let mut line = 1;
    let mut start = 1;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if in_quotes {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => in_quotes = false,
                c => {
                    if c == '\n' {
                        line += 1;
                    }
                    field.push(c);
                }
            }
            continue;
        }
        match c {
            '"' if field.is_empty() => in_quotes = true,
            ',' => fields.push(std::mem::take(&mut field)),
            '\r' if chars.peek() == Some(&'\n') => {}
            '\n' => {
                if !(fields.is_empty() && field.is_empty()) {
                    fields.push(std::mem::take(&mut field));
                    records.push((start, std::mem::take(&mut fields)));
                }
                line += 1;
                start = line;
            }
            c => field.push(c),
        }
    }
    if in_quotes {
        return Err((start, "unterminated quoted field".to_string()));
    }
    if !(fields.is_empty() && field.is_empty()) {
        fields.push(field);
        records.push((start, fields));
    }
    Ok(records)
}

/// Writes `bytes` to `<path>.tmp` and renames it to `path`, creating missing parent folders.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| EvalError::Io { path: p, source }
    };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io(parent))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(|source| {
        let _ = std::fs::remove_file(&tmp);
        EvalError::Io {
            path: path.to_path_buf(),
            source,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(set: &str, model: &str, class: Class, p: f64, r: f64, f1: f64) -> EvalRecord {
        EvalRecord {
            set: set.to_string(),
            model: model.to_string(),
            class,
            precision: p,
            recall: r,
            f1,
            ap: 0.25,
            tp: 3,
            fp: 2,
            r#fn: 1,
            n_gt: 4,
            score_threshold: 0.3,
            criterion: "bev_center(car=2m;cyc=1m;ped=1m)".to_string(),
            f1_lo: Some(f1 * 0.9),
            f1_hi: Some(f1 * 1.1),
        }
    }

    #[test]
    fn undefined_values_print_as_dashes() {
        let mut none = rec("s", "m", Class::Cyc, 0.0, 0.0, 0.0);
        (none.tp, none.fp, none.r#fn, none.n_gt) = (0, 0, 0, 0);
        let mut only_fp = rec("s", "m", Class::Ped, 0.0, 0.0, 0.0);
        (only_fp.tp, only_fp.fp, only_fp.r#fn, only_fp.n_gt) = (0, 3, 0, 0);
        let car = rec("s", "m", Class::Car, 0.5, 0.5, 0.5);
        let table = markdown_table(&[none, only_fp, car]);
        let row = table.lines().nth(2).expect("row");
        // Cyc, Car, Ped per metric: Cyc undefined everywhere; Ped has a precision of 0 and an
        // F1 of 0 (false positives only) but no recall.
        assert_eq!(
            row,
            "| s | m | - | 50.0% | 0.0% | - | 50.0% | - | - | 50.0% | 0.0% |"
        );
    }

    /// Rows 1a, 1b and 2a of the paper's Table 1 (classes given in our Car, Cyc, Ped order).
    fn paper_rows() -> Vec<EvalRecord> {
        let mut v = Vec::new();
        for (set, model, car, cyc, ped) in [
            (
                "synchronized",
                "baseline",
                (0.409, 0.745, 0.528),
                (0.228, 0.540, 0.321),
                (0.226, 0.376, 0.282),
            ),
            (
                "synchronized",
                "augmented",
                (0.403, 0.746, 0.524),
                (0.216, 0.536, 0.308),
                (0.229, 0.375, 0.285),
            ),
            (
                "camera-stale-100ms",
                "baseline",
                (0.306, 0.456, 0.366),
                (0.102, 0.229, 0.141),
                (0.071, 0.057, 0.063),
            ),
        ] {
            for (class, (p, r, f)) in [(Class::Car, car), (Class::Cyc, cyc), (Class::Ped, ped)] {
                v.push(rec(set, model, class, p, r, f));
            }
        }
        v
    }

    #[test]
    fn markdown_table_snapshot() {
        let expected = "\
| Validation dataset | Model | Precision Cyc | Precision Car | Precision Ped | Recall Cyc | Recall Car | Recall Ped | F1-score Cyc | F1-score Car | F1-score Ped |
|:---|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|
| synchronized | baseline | **22.8%** | **40.9%** | 22.6% | **54.0%** | 74.5% | **37.6%** | **32.1%** | **52.8%** | 28.2% |
|  | augmented | 21.6% | 40.3% | **22.9%** | 53.6% | **74.6%** | 37.5% | 30.8% | 52.4% | **28.5%** |
| camera-stale-100ms | baseline | 10.2% | 30.6% | 7.1% | 22.9% | 45.6% | 5.7% | 14.1% | 36.6% | 6.3% |

Matching: bev_center(car=2m;cyc=1m;ped=1m); score threshold: 0.3.
";
        let got = markdown_table(&paper_rows());
        assert_eq!(got, expected, "\n{got}");
    }

    #[test]
    fn markdown_ties_missing_and_single_row() {
        // Ties as printed are both bold; a missing class is `-`; `|` is escaped.
        let recs = vec![
            rec("a|b", "m1", Class::Car, 0.3211, 0.5, 0.5),
            rec("a|b", "m2", Class::Car, 0.3209, 0.4, 0.4),
        ];
        let t = markdown_table(&recs);
        let rows: Vec<&str> = t.lines().skip(2).take(2).collect();
        assert_eq!(
            rows[0],
            "| a\\|b | m1 | - | **32.1%** | - | - | **50.0%** | - | - | **50.0%** | - |"
        );
        assert_eq!(
            rows[1],
            "|  | m2 | - | **32.1%** | - | - | 40.0% | - | - | 40.0% | - |"
        );
        // One row: nothing to compare, nothing bold.
        let t = markdown_table(&recs[..1]);
        assert!(!t.contains("**"), "{t}");
        // No records: the header only.
        assert_eq!(markdown_table(&[]).lines().count(), 2);
    }

    #[test]
    fn f1_intervals_table() {
        let mut recs = paper_rows();
        (recs[1].n_gt, recs[1].f1_lo, recs[1].f1_hi) = (0, None, None);
        (recs[2].f1_lo, recs[2].f1_hi) = (None, None);
        let t = markdown_f1_intervals(&recs);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 2 + 3, "{t}");
        // Paper order Cyc, Car, Ped; Car F1 0.528 with the test interval 0.9x-1.1x; no Cyc
        // objects: `-`; Ped without an interval: the value alone.
        assert_eq!(
            lines[2],
            "| synchronized | baseline | - | 52.8% (47.5-58.1) | 28.2% |"
        );
    }

    #[test]
    fn csv_and_json_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut recs = paper_rows();
        // Awkward strings and non-round numbers must survive.
        recs[0].set = "with, comma and \"quotes\"\nand a line break".to_string();
        recs[1].precision = 1.0 / 3.0;
        recs[2].score_threshold = 0.123_456_79;
        // A record without an interval (no ground truth) keeps it absent.
        (recs[3].f1_lo, recs[3].f1_hi) = (None, None);
        let csv = dir.path().join("nested/out/eval.csv");
        write_csv(&csv, &recs).unwrap();
        assert_eq!(read_csv(&csv).unwrap(), recs);
        let text = std::fs::read_to_string(&csv).unwrap();
        assert!(text.starts_with(
            "set,model,class,precision,recall,f1,ap,tp,fp,fn,n_gt,score_threshold,criterion,f1_lo,\
             f1_hi\n"
        ));
        // A file from before the interval columns reads, without intervals.
        let legacy = dir.path().join("legacy.csv");
        std::fs::write(
            &legacy,
            format!(
                "{}\ns,m,Car,0.5,0.25,0.3,0.2,1,1,3,4,0.3,c\n",
                CSV_COLUMNS[..13].join(",")
            ),
        )
        .unwrap();
        let old = read_csv(&legacy).unwrap();
        assert_eq!((old[0].f1, old[0].f1_lo, old[0].f1_hi), (0.3, None, None));

        let json = dir.path().join("eval.json");
        write_json(&json, &recs).unwrap();
        let parsed: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let first = &parsed[0];
        for key in CSV_COLUMNS {
            assert!(first.get(key).is_some(), "JSON lacks `{key}`");
        }
        assert_eq!(first["class"], "Car");
        assert_eq!(first["fn"], 1);
        let back: Vec<EvalRecord> =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(back, recs);
        assert_eq!(read_json(&json).unwrap(), recs);

        // Atomic writes leave no temporary file behind.
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.csv");
        let msg = read_csv(&missing).unwrap_err().to_string();
        assert!(msg.contains("missing.csv"), "{msg}");

        let bad = dir.path().join("bad.csv");
        std::fs::write(&bad, "set,model\nx,y\n").unwrap();
        let msg = read_csv(&bad).unwrap_err().to_string();
        assert!(msg.contains("bad.csv") && msg.contains("line 1"), "{msg}");

        let bad_row = dir.path().join("bad_row.csv");
        let mut text = CSV_COLUMNS.join(",");
        text.push_str("\ns,m,Truck,1,1,1,1,1,0,0,1,0.5,c,,\n");
        std::fs::write(&bad_row, text).unwrap();
        let msg = read_csv(&bad_row).unwrap_err().to_string();
        assert!(msg.contains("line 2") && msg.contains("Truck"), "{msg}");

        let bad_json = dir.path().join("bad.json");
        std::fs::write(&bad_json, "[{").unwrap();
        let msg = read_json(&bad_json).unwrap_err().to_string();
        assert!(msg.contains("bad.json"), "{msg}");

        // Writing where a folder is in the way fails naming the path.
        let blocked = dir.path().join("blocked");
        std::fs::create_dir(&blocked).unwrap();
        let msg = write_json(&blocked, &[]).unwrap_err().to_string();
        assert!(msg.contains("blocked"), "{msg}");
    }
}
