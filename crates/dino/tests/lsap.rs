//! The assignment solver wrapper against SciPy's `linear_sum_assignment`
//! (`scripts/fixtures/lsap_fixtures.py`, committed in `tests/fixtures/lsap.json`).

use serde::Deserialize;
use stalefusion_dino::matcher::linear_sum_assignment;

#[derive(Deserialize)]
struct Case {
    rows: usize,
    cols: usize,
    cost: Vec<f64>,
    unique: bool,
    assigned_rows: Vec<usize>,
    assigned_cols: Vec<usize>,
    total: f64,
}

#[derive(Deserialize)]
struct Fixture {
    cases: Vec<Case>,
}

#[test]
fn matches_scipy_linear_sum_assignment() {
    let f: Fixture =
        serde_json::from_str(include_str!("fixtures/lsap.json")).expect("fixture parses");
    assert!(!f.cases.is_empty());
    for (i, c) in f.cases.iter().enumerate() {
        let a = linear_sum_assignment(&c.cost, c.rows, c.cols).expect("solvable");
        let what = format!("case {i} ({}x{})", c.rows, c.cols);
        assert_eq!(a.rows.len(), c.rows.min(c.cols), "{what}: size");
        // A valid assignment: rows increasing, columns distinct.
        assert!(a.rows.windows(2).all(|w| w[0] < w[1]), "{what}: rows");
        let mut cols = a.cols.clone();
        cols.sort_unstable();
        cols.dedup();
        assert_eq!(cols.len(), a.cols.len(), "{what}: columns distinct");
        let total = a.total_cost(&c.cost, c.cols);
        assert!(
            (total - c.total).abs() <= 1e-9 * c.total.abs().max(1.0),
            "{what}: total {total} vs SciPy {}",
            c.total
        );
        if c.unique {
            assert_eq!(a.rows, c.assigned_rows, "{what}: rows");
            assert_eq!(a.cols, c.assigned_cols, "{what}: cols");
        }
    }
}

#[derive(Deserialize)]
struct MatcherCase {
    logits: Vec<f32>,
    num_classes: usize,
    boxes: Vec<[f32; 4]>,
    labels: Vec<usize>,
    gt_boxes: Vec<[f32; 4]>,
    cost: Vec<f64>,
    queries: Vec<usize>,
    objects: Vec<usize>,
}

#[derive(Deserialize)]
struct MatcherFixture {
    matcher: MatcherCase,
}

/// The matcher's cost matrix (DINO's formula in numpy) and assignment (SciPy) for one image.
#[test]
fn matcher_matches_dino_formula_and_scipy() {
    use stalefusion_dino::matcher::{MatcherConfig, Predictions, Targets};
    let f: MatcherFixture =
        serde_json::from_str(include_str!("fixtures/lsap.json")).expect("fixture parses");
    let m = f.matcher;
    let matcher = MatcherConfig::new().init();
    let pred = Predictions {
        logits: &m.logits,
        num_classes: m.num_classes,
        boxes: &m.boxes,
        targets_3d: None,
    };
    let targets = Targets {
        labels: &m.labels,
        boxes: &m.gt_boxes,
        targets_3d: None,
    };
    let cost = matcher.cost_matrix(&pred, &targets);
    assert_eq!(cost.len(), m.cost.len());
    for (i, (got, want)) in cost.iter().zip(&m.cost).enumerate() {
        assert!((got - want).abs() <= 1e-4, "cost[{i}]: {got} vs {want}");
    }
    let matching = matcher.match_image(&pred, &targets).unwrap();
    assert_eq!(matching.queries, m.queries);
    assert_eq!(matching.objects, m.objects);
}
