//! The staleness curve: F1 per class against the staleness of one modality at a time, from
//! −200 ms (that modality ahead of the others) to +200 ms.

use std::path::PathBuf;

use burn::prelude::*;
use stalefusion_detector::{Detector, DetectorConfig};
use stalefusion_eval::EvalResult;
use stalefusion_geom::Class;

use crate::config::EvalSet;
use crate::error::RunError;
use crate::evaluate::{EvalOptions, evaluate};

/// The modalities a curve sweeps, in order.
pub const CURVE_MODALITIES: [&str; 3] = ["camera", "lidar", "radar"];

/// One point of the curve: a modality at one staleness.
#[derive(Debug, Clone)]
pub struct CurvePoint {
    /// `camera`, `lidar` or `radar`.
    pub modality: &'static str,
    /// Its staleness, ms (negative: newer than the others).
    pub staleness_ms: i64,
    /// The metrics per class.
    pub result: EvalResult,
}

/// The staleness offsets of a curve with `step_ms` between points: every multiple of the
/// step in [−200, 200] ms.
pub fn curve_offsets(step_ms: u32) -> Vec<i64> {
    let step = step_ms.max(1) as i64;
    (-200 / step..=200 / step).map(|i| i * step).collect()
}

/// What a staleness curve sweeps.
#[derive(Debug, Clone)]
pub struct CurveSpec {
    /// Staleness between points, ms ([`curve_offsets`]).
    pub step_ms: u32,
    /// The modalities swept, of [`CURVE_MODALITIES`].
    pub modalities: Vec<&'static str>,
}

/// Evaluates `model` with each modality of `spec` stale by each of its offsets (the
/// `<modality>-stale-<ms>ms` sets, under `base`'s sample config and reference convention);
/// `progress(set, done, total)` is called after every batch.
pub fn staleness_curve(
    model: &Detector,
    cfg: &DetectorConfig,
    val_logs: &[PathBuf],
    base: &EvalOptions,
    spec: &CurveSpec,
    device: &Device,
    progress: &dyn Fn(&str, usize, usize),
) -> Result<Vec<CurvePoint>, RunError> {
    let offsets = curve_offsets(spec.step_ms);
    let mut points = Vec::new();
    for &modality in &spec.modalities {
        let sets = offsets
            .iter()
            .map(|ms| {
                EvalSet::parse(&format!("{modality}-stale-{ms}ms")).map_err(RunError::EvalSet)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let opts = EvalOptions {
            sets,
            by_range: false,
            ..base.clone()
        };
        let results = evaluate(model, cfg, val_logs, &opts, device, progress)?;
        for (&staleness_ms, r) in offsets.iter().zip(results) {
            points.push(CurvePoint {
                modality,
                staleness_ms,
                result: r.result,
            });
        }
    }
    Ok(points)
}

/// The curve as CSV: one row per point and class, with the F1 interval where there is one.
pub fn curve_csv(points: &[CurvePoint]) -> String {
    let mut csv = String::from("modality,staleness_ms,class,precision,recall,f1,ap,f1_lo,f1_hi\n");
    for p in points {
        for class in Class::ALL {
            let m = p.result.class(class);
            let [lo, hi] = m.f1_interval.unwrap_or([f64::NAN; 2]);
            csv.push_str(&format!(
                "{},{},{},{},{},{},{},{lo},{hi}\n",
                p.modality,
                p.staleness_ms,
                class.name(),
                m.precision,
                m.recall,
                m.f1,
                m.ap
            ));
        }
    }
    csv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_span_plus_minus_200_ms_through_zero() {
        assert_eq!(
            curve_offsets(50),
            vec![-200, -150, -100, -50, 0, 50, 100, 150, 200]
        );
        assert_eq!(curve_offsets(150), vec![-150, 0, 150]);
        assert_eq!(curve_offsets(0).len(), 401);
    }

    #[test]
    fn the_csv_has_a_row_per_point_and_class() {
        let result = EvalResult {
            criterion: "bev".into(),
            frames: 1,
            nan_scores: 0,
            classes: Class::ALL
                .iter()
                .map(|&class| stalefusion_eval::ClassMetrics {
                    class,
                    precision: 0.5,
                    recall: 0.25,
                    f1: 1.0 / 3.0,
                    ap: 0.2,
                    tp: 1,
                    fp: 1,
                    r#fn: 3,
                    n_gt: 4,
                    score_threshold: 0.3,
                    f1_interval: None,
                })
                .collect(),
        };
        let points = [
            CurvePoint {
                modality: "camera",
                staleness_ms: -50,
                result: result.clone(),
            },
            CurvePoint {
                modality: "radar",
                staleness_ms: 100,
                result,
            },
        ];
        let csv = curve_csv(&points);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 1 + 2 * Class::ALL.len());
        assert!(lines[1].starts_with("camera,-50,"), "{}", lines[1]);
        assert!(lines[6].starts_with("radar,100,"), "{}", lines[6]);
        assert!(lines.iter().skip(1).all(|l| l.split(',').count() == 9));
        assert!(
            lines[1].ends_with(",0.5,0.25,0.3333333333333333,0.2,NaN,NaN"),
            "{}",
            lines[1]
        );
    }
}
