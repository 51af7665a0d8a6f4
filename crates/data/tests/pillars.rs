//! Pillar binning against a direct computation.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use stalefusion_data::{LIDAR_FEATURES, Pillars, PointSet, bin_points, grid_size};

fn point_set(points: &[([f32; 2], [f32; 6])]) -> PointSet {
    let mut s = PointSet::empty(&LIDAR_FEATURES);
    for (uv, f) in points {
        s.uv.push(*uv);
        s.features.extend_from_slice(f);
        s.dt.push(f[5]);
    }
    s
}

/// Checks `p` against the definition, cell by cell.
fn check(set: &PointSet, p: &Pillars, w: u32, h: u32, stride: u32, n: usize) {
    let (gh, gw) = grid_size(w, h, stride);
    assert_eq!(
        (p.grid_h, p.grid_w, p.max_points, p.num_features),
        (gh, gw, n, 11)
    );
    let s = stride as f32;
    let mut cells: Vec<Vec<usize>> = vec![Vec::new(); gh * gw];
    for (i, uv) in set.uv.iter().enumerate() {
        let (row, col) = ((uv[1] / s) as usize, (uv[0] / s) as usize);
        cells[row * gw + col].push(i);
    }
    let non_empty: Vec<usize> = (0..cells.len()).filter(|&c| !cells[c].is_empty()).collect();
    assert_eq!(
        p.cells,
        non_empty.iter().map(|&c| c as u32).collect::<Vec<_>>()
    );
    let mut dropped = 0;
    for (pi, &c) in non_empty.iter().enumerate() {
        let members = &cells[c];
        let kept: Vec<usize> = (0..n)
            .map(|slot| p.point_index[pi * n + slot])
            .filter(|&i| i != u32::MAX)
            .map(|i| i as usize)
            .collect();
        if members.len() <= n {
            assert_eq!(&kept, members, "a pillar holds exactly its cell's points");
        } else {
            assert_eq!(kept.len(), n);
            assert!(kept.windows(2).all(|w| w[0] < w[1]), "input order");
            assert!(kept.iter().all(|i| members.contains(i)));
            dropped += members.len() - n;
        }
        assert_eq!(p.count(pi), kept.len());
        let mean: Vec<f64> = (0..3)
            .map(|k| kept.iter().map(|&i| set.point(i)[k] as f64).sum::<f64>() / kept.len() as f64)
            .collect();
        let (row, col) = p.cell_of(pi);
        assert_eq!(row * gw + col, c);
        for (slot, &i) in kept.iter().enumerate() {
            let f = p.slot(pi, slot);
            assert_eq!(&f[..6], set.point(i));
            for k in 0..3 {
                assert!((f[6 + k] as f64 - (set.point(i)[k] as f64 - mean[k])).abs() < 1e-4);
            }
            assert!((f[9] - (set.uv[i][0] - (col as f32 + 0.5) * s)).abs() < 1e-4);
            assert!((f[10] - (set.uv[i][1] - (row as f32 + 0.5) * s)).abs() < 1e-4);
            assert_eq!(p.mask[pi * n + slot], 1);
        }
        for slot in kept.len()..n {
            assert_eq!(p.mask[pi * n + slot], 0);
            assert!(p.slot(pi, slot).iter().all(|&x| x == 0.0));
        }
    }
    assert_eq!(p.dropped, dropped);
    assert_eq!(p.features.len(), p.len() * n * 11);
    // The dense layout: every cell row-major, empty cells zero.
    let (dense, dmask) = p.to_dense();
    assert_eq!(dense.len(), gh * gw * n * 11);
    for c in 0..gh * gw {
        let filled = non_empty.iter().position(|&x| x == c);
        for slot in 0..n {
            let m = dmask[c * n + slot];
            let f = &dense[(c * n + slot) * 11..(c * n + slot + 1) * 11];
            match filled {
                Some(pi) => {
                    assert_eq!(m, p.mask[pi * n + slot] as f32);
                    assert_eq!(f, p.slot(pi, slot));
                }
                None => assert!(m == 0.0 && f.iter().all(|&x| x == 0.0)),
            }
        }
    }
    assert!(p.write_dense(&mut [0.0; 3], &mut [0.0; 1]).is_err());
}

#[test]
fn hand_made_cells() {
    // 24 x 16 image, stride 8: 2 x 3 cells.
    let pts = [
        ([1.0, 1.0], [1.0, 2.0, 3.0, 0.5, 3.7, 0.0]),
        ([7.5, 7.5], [3.0, 2.0, 5.0, 0.1, 6.0, 0.01]),
        ([20.0, 12.0], [0.0, 0.0, 10.0, 0.2, 10.0, -0.02]),
    ];
    let set = point_set(&pts);
    let p = bin_points(&set, 24, 16, 8, 4, &mut ChaCha8Rng::seed_from_u64(0));
    assert_eq!(p.cells, vec![0, 5]);
    // Cell 0: mean (2, 2, 4); first point offsets (-1, 0, -1), cell centre (4, 4).
    assert_eq!(&p.slot(0, 0)[6..], &[-1.0, 0.0, -1.0, -3.0, -3.0]);
    assert_eq!(&p.slot(0, 1)[6..], &[1.0, 0.0, 1.0, 3.5, 3.5]);
    assert_eq!(&p.slot(1, 0)[6..], &[0.0, 0.0, 0.0, 0.0, 0.0]);
    check(&set, &p, 24, 16, 8, 4);
}

#[test]
fn subsampling_is_reproducible_and_uniform() {
    let pts: Vec<([f32; 2], [f32; 6])> = (0..20)
        .map(|i| ([3.0, 3.0], [i as f32, 0.0, 1.0, 0.0, 1.0, 0.0]))
        .collect();
    let set = point_set(&pts);
    let a = bin_points(&set, 8, 8, 8, 4, &mut ChaCha8Rng::seed_from_u64(5));
    let b = bin_points(&set, 8, 8, 8, 4, &mut ChaCha8Rng::seed_from_u64(5));
    assert_eq!(a, b);
    // Every point is kept with probability 4/20 over many seeds.
    let mut hits = [0usize; 20];
    let trials = 4000;
    for seed in 0..trials {
        let p = bin_points(&set, 8, 8, 8, 4, &mut ChaCha8Rng::seed_from_u64(seed));
        check(&set, &p, 8, 8, 8, 4);
        for &i in &p.point_index {
            hits[i as usize] += 1;
        }
    }
    let expect = trials as f64 * 0.2;
    let sd = (trials as f64 * 0.2 * 0.8).sqrt();
    for h in hits {
        assert!((h as f64 - expect).abs() < 5.0 * sd, "{h} vs {expect}");
    }
}

#[test]
fn empty_input_gives_no_pillars() {
    let set = PointSet::empty(&LIDAR_FEATURES);
    let p = bin_points(&set, 100, 50, 8, 32, &mut ChaCha8Rng::seed_from_u64(0));
    assert!(p.is_empty());
    assert_eq!((p.grid_h, p.grid_w, p.num_features), (7, 13, 11));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn pillars_match_the_definition(
        w in 1u32..80,
        h in 1u32..60,
        stride in 1u32..12,
        n in 1usize..6,
        seed in any::<u64>(),
        raw in proptest::collection::vec((0.0f32..1.0, 0.0f32..1.0, -50.0f32..50.0, -5.0f32..5.0, 1.0f32..80.0), 0..200),
    ) {
        let pts: Vec<([f32; 2], [f32; 6])> = raw
            .iter()
            .map(|&(fu, fv, x, y, z)| {
                let uv = [(fu * w as f32).min(w as f32 - 1e-3), (fv * h as f32).min(h as f32 - 1e-3)];
                (uv, [x, y, z, 0.5, z.abs(), fu - 0.5])
            })
            .collect();
        let set = point_set(&pts);
        let p = bin_points(&set, w, h, stride, n, &mut ChaCha8Rng::seed_from_u64(seed));
        check(&set, &p, w, h, stride, n);
    }
}

#[test]
fn nearest_per_cell_takes_the_smallest_positive_value_of_real_points() {
    // A 1 x 3 grid, two slots of two features per pillar; pillars in cells 0 and 2.
    let p = Pillars {
        grid_h: 1,
        grid_w: 3,
        max_points: 2,
        num_features: 2,
        cells: vec![0, 2],
        // Cell 0: 12 m and 7 m. Cell 2: a real 0 (not a depth) and a padding slot whose
        // value must be ignored.
        features: vec![0.0, 12.0, 0.0, 7.0, 0.0, 0.0, 0.0, 3.0],
        mask: vec![1, 1, 1, 0],
        point_index: vec![0, 1, 2, u32::MAX],
        dropped: 0,
    };
    let got = p.nearest_per_cell(1);
    assert_eq!(got[0], 7.0);
    assert!(got[1].is_infinite() && got[2].is_infinite(), "{got:?}");
}

/// The depth read's maps at 1x, 2x and 4x the grid, by hand: a 1 x 2 grid of 8-pixel cells.
#[test]
fn nearest_levels_place_each_point_by_its_pixel() {
    let point = |u: f32, v: f32, z: f32| ([u, v], [0.0, 0.0, z, 0.0, z.abs(), 0.0]);
    let set = point_set(&[
        point(1.0, 1.0, 5.0),   // cell 0, top-left quarter
        point(7.0, 7.0, 3.0),   // cell 0, bottom-right quarter
        point(6.0, 1.0, 2.0),   // cell 0, top-right quarter: the cell's nearest
        point(12.0, 4.0, -1.0), // cell 1, behind the camera: never a depth
        point(9.0, 2.0, 4.0),   // cell 1, second quarter row, first column
    ]);
    let p = bin_points(&set, 16, 8, 8, 4, &mut ChaCha8Rng::seed_from_u64(0));
    let [l0, l1, l2] = p.nearest_levels(2, 8.0);
    assert_eq!(l0, vec![2.0, 4.0]);
    #[rustfmt::skip]
    assert_eq!(l1, vec![
        5.0, 2.0, 4.0, 0.0,
        0.0, 3.0, 0.0, 0.0,
    ]);
    let mut want = vec![0.0; 4 * 8];
    want[0] = 5.0;
    want[3] = 2.0;
    want[3 * 8 + 3] = 3.0;
    want[8 + 4] = 4.0;
    assert_eq!(l2, want);
    // No point at all: every level is empty.
    let none = bin_points(
        &point_set(&[]),
        16,
        8,
        8,
        4,
        &mut ChaCha8Rng::seed_from_u64(0),
    );
    let [e0, e1, e2] = none.nearest_levels(2, 8.0);
    assert_eq!((e0.len(), e1.len(), e2.len()), (2, 8, 32));
    assert!(e0.iter().chain(&e1).chain(&e2).all(|&z| z == 0.0));
}
