//! Evaluation of stalefusion detections against ground truth: greedy one-to-one matching per
//! frame and class, precision / recall / F1 at a score threshold and AP over all thresholds,
//! per class, and the paper's Table 1 (precision, recall, F1 for Cyc, Car, Ped per validation
//! set and model) as CSV, JSON and Markdown.
//!
//! The rules (matching, criteria and their defaults, ignore semantics, definitions when a ratio
//! is undefined) are written down in `docs/evaluation.md`.
//!
//! Depends only on `stalefusion-geom` (boxes, classes, detections) and serde; it knows nothing
//! of logs, tensors or the model. The caller converts its targets into [`GroundTruth`].
//!
//! ```
//! use stalefusion_eval::{Evaluator, GroundTruth, MatchCriterion};
//! use stalefusion_geom::{Box2, Box3, Class, Detection};
//! use stalefusion_geom::nalgebra::{Point3, Vector3};
//!
//! let box3 = Box3::in_camera(
//!     Point3::new(0.0, 1.0, 20.0),
//!     Vector3::new(4.5, 1.8, 1.5),
//!     0.0,
//!     Vector3::zeros(),
//! );
//! let box2 = Box2::new(100.0, 100.0, 200.0, 160.0);
//! let det = Detection { class: Class::Car, score: 0.9, box2, box3 };
//! let gt = GroundTruth::new(Class::Car, box2, box3);
//!
//! let mut eval = Evaluator::new(MatchCriterion::default()).unwrap();
//! eval.add_frame(&[det], &[gt]);
//! let result = eval.finish(0.5);
//! let car = result.class(Class::Car);
//! assert_eq!((car.tp, car.fp, car.r#fn), (1, 0, 0));
//! assert_eq!(car.f1, 1.0);
//! ```

pub mod criterion;
pub mod diagnose;
pub mod error;
pub mod matching;
pub mod metrics;
pub mod report;

pub use criterion::MatchCriterion;
pub use diagnose::{Diagnoser, Diagnosis, markdown_diagnosis};
pub use error::EvalError;
pub use matching::{FrameMatch, GroundTruth, Outcome, match_frame};
pub use metrics::{
    BOOTSTRAP_RESAMPLES, ClassMetrics, EvalResult, Evaluator, PrPoint, average_precision,
    best_f1_threshold,
};
pub use report::{
    CSV_COLUMNS, EvalRecord, markdown_f1_intervals, markdown_table, read_csv, read_json, write_csv,
    write_json,
};
