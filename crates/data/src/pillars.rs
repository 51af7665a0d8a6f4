//! Perspective-view pillar binning: the image grid at stride `s` (`ceil(H/s) x ceil(W/s)`
//! cells) defines the pillars, each the frustum behind one cell. Every point goes to the cell
//! of its pixel; a pillar keeps up to `N` points (more are subsampled reproducibly from the
//! sample's random stream), in the PointPillars layout `(P non-empty pillars, N, D)` plus the
//! cell of each pillar.
//!
//! The pillar features `D = F + 5` of a point are its `F` point features followed by the
//! PointPillars augmentations: the offsets of its camera-frame `x, y, z` to the mean of the
//! pillar's kept points, and the offsets of its pixel `u, v` to the cell centre.
//!
//! The sparse form ([`Pillars`]: non-empty pillars and their cells) is what a sample holds;
//! [`Pillars::write_dense`] scatters it into the dense `[grid_h * grid_w, N, D]` + mask layout
//! of the `pillars` crate's encoder (cells row-major), e.g. into a batch buffer.

use rand::{Rng, RngExt};

use crate::points::PointSet;

/// The pillars of one modality of one sample.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Pillars {
    /// Grid rows `ceil(H / stride)`.
    pub grid_h: usize,
    /// Grid columns `ceil(W / stride)`.
    pub grid_w: usize,
    /// Points per pillar `N`.
    pub max_points: usize,
    /// Features per point `D` (point features + 5 augmentations).
    pub num_features: usize,
    /// Flat cell index `row * grid_w + col` of every non-empty pillar, ascending.
    pub cells: Vec<u32>,
    /// `[P, N, D]` row-major; padding slots are zero.
    pub features: Vec<f32>,
    /// `[P, N]`: 1 for a real point, 0 for padding.
    pub mask: Vec<u8>,
    /// For every kept slot `[P, N]`, the index of its point in the [`PointSet`] (`u32::MAX`
    /// for padding).
    pub point_index: Vec<u32>,
    /// Points left out because their pillar was full.
    pub dropped: usize,
}

impl Pillars {
    /// Number of non-empty pillars `P`.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    /// Whether no pillar holds a point.
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// `(row, col)` of pillar `p`.
    pub fn cell_of(&self, p: usize) -> (usize, usize) {
        let c = self.cells[p] as usize;
        (c / self.grid_w.max(1), c % self.grid_w.max(1))
    }

    /// Number of real points in pillar `p`.
    pub fn count(&self, p: usize) -> usize {
        let n = self.max_points;
        self.mask[p * n..(p + 1) * n]
            .iter()
            .filter(|&&m| m != 0)
            .count()
    }

    /// The features of slot `slot` of pillar `p`.
    pub fn slot(&self, p: usize, slot: usize) -> &[f32] {
        let d = self.num_features;
        let i = (p * self.max_points + slot) * d;
        &self.features[i..i + d]
    }

    /// Per grid cell (row-major), the smallest positive value of point feature `feature` over
    /// the cell's real points, infinite where there is none: with the LiDAR's `z` column,
    /// the nearest point's depth, as the detector's depth map (used by the depth examples).
    pub fn nearest_per_cell(&self, feature: usize) -> Vec<f64> {
        let mut nearest = vec![f64::INFINITY; self.grid_h * self.grid_w];
        for (p, &cell) in self.cells.iter().enumerate() {
            for slot in 0..self.max_points {
                let v = f64::from(self.slot(p, slot)[feature]);
                if self.mask[p * self.max_points + slot] != 0 && v > 0.0 {
                    let c = &mut nearest[cell as usize];
                    *c = c.min(v);
                }
            }
        }
        nearest
    }

    /// The nearest-depth maps of the detector's depth read, at 1x, 2x and 4x the grid's
    /// resolution (level `l`: `[grid_h·2^l · grid_w·2^l]`, row-major): the smallest positive
    /// value of point feature `feature` over the real points whose pixel falls in that cell,
    /// `0` where none does. A point's half and quarter cell come from its pixel's offsets to
    /// the cell centre (the last two features: `u`, then `v`) at a cell size of `stride`
    /// pixels; built here once per sample instead of as `[B, P, N, 16]` tensors per forward.
    pub fn nearest_levels(&self, feature: usize, stride: f32) -> [Vec<f32>; 3] {
        let (gh, gw, n, d) = (self.grid_h, self.grid_w, self.max_points, self.num_features);
        let mut levels = [1usize, 2, 4].map(|f| vec![f32::MAX; gh * f * gw * f]);
        // The quarter of the cell an offset falls in (0..4), as the f32 expression
        // `floor((offset + s/2) / (s/4))` clamped; a half is two quarters.
        let quarter = |offset: f32| {
            ((offset + stride / 2.0) / (stride / 4.0))
                .floor()
                .clamp(0.0, 3.0) as usize
        };
        for (p, &cell) in self.cells.iter().enumerate() {
            let (row, col) = (cell as usize / gw.max(1), cell as usize % gw.max(1));
            for slot in 0..n {
                let i = p * n + slot;
                let pt = &self.features[i * d..(i + 1) * d];
                let z = pt[feature];
                if self.mask[i] == 0 || z.is_nan() || z <= 0.0 {
                    continue;
                }
                let (qr, qc) = (quarter(pt[d - 1]), quarter(pt[d - 2]));
                let cells = [
                    row * gw + col,
                    (row * 2 + qr / 2) * gw * 2 + col * 2 + qc / 2,
                    (row * 4 + qr) * gw * 4 + col * 4 + qc,
                ];
                for (map, c) in levels.iter_mut().zip(cells) {
                    map[c] = map[c].min(z);
                }
            }
        }
        for map in &mut levels {
            for z in map.iter_mut().filter(|z| **z == f32::MAX) {
                *z = 0.0;
            }
        }
        levels
    }

    /// Lengths of the dense layout: `grid_h * grid_w * N * D` features and
    /// `grid_h * grid_w * N` mask values.
    pub fn dense_len(&self) -> (usize, usize) {
        let cells = self.grid_h * self.grid_w;
        (
            cells * self.max_points * self.num_features,
            cells * self.max_points,
        )
    }

    /// Scatters the pillars into the dense layout the pillar encoder takes: every cell of the
    /// grid in row-major order, `features: [grid_h * grid_w, N, D]` (empty cells and padding
    /// zero) and `mask: [grid_h * grid_w, N]` (1.0 real, 0.0 padding). The slices (e.g. one
    /// sample's part of a batch buffer) must have the [`Pillars::dense_len`] lengths.
    pub fn write_dense(&self, features: &mut [f32], mask: &mut [f32]) -> Result<(), String> {
        let (nf, nm) = self.dense_len();
        if features.len() != nf || mask.len() != nm {
            return Err(format!(
                "dense pillars need {nf} features and {nm} mask values, got {} and {}",
                features.len(),
                mask.len()
            ));
        }
        features.fill(0.0);
        mask.fill(0.0);
        let (n, d) = (self.max_points, self.num_features);
        for (p, &cell) in self.cells.iter().enumerate() {
            let c = cell as usize;
            features[c * n * d..(c + 1) * n * d]
                .copy_from_slice(&self.features[p * n * d..(p + 1) * n * d]);
            for (dst, &m) in mask[c * n..(c + 1) * n]
                .iter_mut()
                .zip(&self.mask[p * n..(p + 1) * n])
            {
                *dst = f32::from(m);
            }
        }
        Ok(())
    }

    /// [`Pillars::write_dense`] into new vectors: `(features, mask)`.
    pub fn to_dense(&self) -> (Vec<f32>, Vec<f32>) {
        let (nf, nm) = self.dense_len();
        let (mut f, mut m) = (vec![0.0; nf], vec![0.0; nm]);
        // The lengths are the ones asked for, so this cannot fail.
        let _ = self.write_dense(&mut f, &mut m);
        (f, m)
    }
}

/// The grid size `(rows, cols)` for an image of `width x height` at `stride`.
pub fn grid_size(width: u32, height: u32, stride: u32) -> (usize, usize) {
    let s = stride.max(1);
    (height.div_ceil(s) as usize, width.div_ceil(s) as usize)
}

/// Bins `points` (pixel coordinates inside a `width x height` image) into pillars of at most
/// `max_points` points. Which points a full pillar keeps is drawn from `rng` (cells in
/// ascending order; kept points stay in their input order).
pub fn bin_points<R: Rng + ?Sized>(
    points: &PointSet,
    width: u32,
    height: u32,
    stride: u32,
    max_points: usize,
    rng: &mut R,
) -> Pillars {
    let (grid_h, grid_w) = grid_size(width, height, stride);
    let f = points.num_features();
    let d = f + 5;
    let n = max_points.max(1);
    let s = stride.max(1) as f32;
    let mut out = Pillars {
        grid_h,
        grid_w,
        max_points: n,
        num_features: d,
        ..Pillars::default()
    };
    if points.is_empty() || grid_h == 0 || grid_w == 0 {
        return out;
    }
    // Counting sort of points by cell (stable: input order within a cell).
    let cell_of = |uv: &[f32; 2]| -> usize {
        let col = ((uv[0] / s).max(0.0) as usize).min(grid_w - 1);
        let row = ((uv[1] / s).max(0.0) as usize).min(grid_h - 1);
        row * grid_w + col
    };
    let cells: Vec<u32> = points.uv.iter().map(|uv| cell_of(uv) as u32).collect();
    let mut start = vec![0u32; grid_h * grid_w + 1];
    for &c in &cells {
        start[c as usize + 1] += 1;
    }
    for i in 1..start.len() {
        start[i] += start[i - 1];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; cells.len()];
    for (i, &c) in cells.iter().enumerate() {
        order[fill[c as usize] as usize] = i as u32;
        fill[c as usize] += 1;
    }
    let non_empty = start.windows(2).filter(|w| w[1] > w[0]).count();
    out.cells.reserve(non_empty);
    out.features.resize(non_empty * n * d, 0.0);
    out.mask.resize(non_empty * n, 0);
    out.point_index.resize(non_empty * n, u32::MAX);

    let mut chosen: Vec<u32> = Vec::with_capacity(n);
    let mut p = 0usize;
    for cell in 0..grid_h * grid_w {
        let (a, b) = (start[cell] as usize, start[cell + 1] as usize);
        if a == b {
            continue;
        }
        chosen.clear();
        chosen.extend_from_slice(&order[a..b]);
        if chosen.len() > n {
            // Partial Fisher-Yates: a uniform n-subset, then back to input order.
            for i in 0..n {
                let j = rng.random_range(i..chosen.len());
                chosen.swap(i, j);
            }
            out.dropped += chosen.len() - n;
            chosen.truncate(n);
            chosen.sort_unstable();
        }
        let inv = 1.0 / chosen.len() as f64;
        let mut mean = [0.0f64; 3];
        for &i in &chosen {
            let q = points.point(i as usize);
            for k in 0..3 {
                mean[k] += q[k] as f64 * inv;
            }
        }
        let (row, col) = (cell / grid_w, cell % grid_w);
        let centre = [(col as f32 + 0.5) * s, (row as f32 + 0.5) * s];
        for (slot, &i) in chosen.iter().enumerate() {
            let q = points.point(i as usize);
            let uv = points.uv[i as usize];
            let base = (p * n + slot) * d;
            let dst = &mut out.features[base..base + d];
            dst[..f].copy_from_slice(q);
            for k in 0..3 {
                dst[f + k] = (q[k] as f64 - mean[k]) as f32;
            }
            dst[f + 3] = uv[0] - centre[0];
            dst[f + 4] = uv[1] - centre[1];
            out.mask[p * n + slot] = 1;
            out.point_index[p * n + slot] = i;
        }
        out.cells.push(cell as u32);
        p += 1;
    }
    out
}
