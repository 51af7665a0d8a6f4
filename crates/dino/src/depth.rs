//! A depth map from the sensor points that starts the 3D head's log depth near the object
//! (`[head] depth_from_points`, [`crate::Center3d::Reference`] only).
//!
//! Without it every query's depth starts at one prior (`depth_prior_m`, the data's typical
//! depth) and the decoder must regress the whole distance from image features; the depth
//! error then dominates the BEV misses (docs/results.md). The map holds, per stride-8 cell,
//! the nearest point in that cell (the object in front wins over the background seen between
//! its points), and the prior where there is none; a query reads the cell under its box's
//! centre. Only the cell itself: the nearest point of its eight neighbours is most often the
//! ground in front of the object (`crates/data/examples/depth_prior.rs` on the benchmark: 14 m
//! too near for cars at the median, against 2.4 m for the cell alone, about half a car's
//! length). For the same reason a small box reads a finer cell when the map has them
//! ([`DepthMap::with_fine_levels`], `[head] depth_fine_cells`).

use burn::prelude::*;

/// The nearest sensor point per cell of one or more grids (metres, `0` where a cell has none),
/// read in `ln z` under a box's centre with the prior where there is no point.
///
/// Level 0 is the `gh x gw` grid; level `l > 0`, when built ([`Self::with_fine_levels`]), is
/// that grid refined `2^l` times in both directions. With finer levels a box reads the
/// coarsest level whose cell is no larger than half the box's shorter side, and the next
/// coarser one where that cell is empty: a far object's stride-8 cell reaches past it, most
/// often onto the ground in front (`crates/data/examples/depth_prior.rs` on the benchmark:
/// for cars beyond 40 m, 11 m from the centre at the median in the stride-8 cell, 1.8 m in
/// the stride-4 one), while a near object's finer cells see through its gaps.
#[derive(Debug, Clone)]
pub struct DepthMap {
    /// Per level `[B, cells]` nearest depths (metres, `0` = no point), row-major.
    nearest: Vec<Tensor<2>>,
    /// `(gh, gw)` of level 0.
    pub grid: (usize, usize),
    ln_prior: f32,
}

impl DepthMap {
    /// The map of each cell's nearest point, `nearest [B, gh·gw]` (metres, `0` where a cell
    /// has no point); cells without a point read `ln_prior`.
    pub fn from_nearest(nearest: Tensor<2>, grid: (usize, usize), ln_prior: f32) -> Self {
        let [_, p] = nearest.dims();
        let (gh, gw) = grid;
        assert_eq!(p, gh * gw, "depth map: {p} cells for a {gh} x {gw} grid");
        Self {
            nearest: vec![nearest],
            grid,
            ln_prior,
        }
    }

    /// Adds finer levels: `fine[l - 1]` is `[B, gh·2^l · gw·2^l]` (level `l`, row-major).
    pub fn with_fine_levels(mut self, fine: Vec<Tensor<2>>) -> Self {
        let (gh, gw) = self.grid;
        for (l, map) in fine.into_iter().enumerate() {
            let f = 1 << (l + 1);
            let [_, p] = map.dims();
            assert_eq!(
                p,
                gh * f * gw * f,
                "depth map: {p} cells at level {}",
                l + 1
            );
            self.nearest.push(map);
        }
        self
    }

    /// `[B, cells]` the nearest depths of level `level` (metres, `0` = no point), if built.
    pub fn level(&self, level: usize) -> Option<&Tensor<2>> {
        self.nearest.get(level)
    }

    /// `[B, gh·gw]` the log depth of every level-0 cell (the prior where there is no point).
    pub fn ln_depth(&self) -> Tensor<2> {
        self.ln(self.nearest[0].clone())
    }

    fn ln(&self, z: Tensor<2>) -> Tensor<2> {
        let empty = z.clone().lower_equal_elem(0.0);
        z.clamp_min(crate::box3d::MIN_DEPTH)
            .log()
            .mask_fill(empty, self.ln_prior)
    }

    /// `[B, N, 1]` the log depth under the centres of `boxes [B, N, 4]` (`cx, cy, w, h` in
    /// `0..1`; centres outside the image read the nearest border cell).
    pub fn at(&self, boxes: Tensor<3>) -> Tensor<3> {
        let (gh, gw) = self.grid;
        let [b, n, _] = boxes.dims();
        let col = |i: usize| boxes.clone().narrow(2, i, 1).reshape([b, n]);
        let read = |level: usize| {
            let f = 1 << level;
            let cell = |i: usize, size: usize| {
                col(i)
                    .mul_scalar(size as f32)
                    .floor()
                    .int()
                    .clamp(0, size as i64 - 1)
            };
            let index = cell(1, gh * f).mul_scalar((gw * f) as i64) + cell(0, gw * f);
            self.nearest[level].clone().gather(1, index)
        };
        let mut z = read(0);
        if self.nearest.len() > 1 {
            // The box's shorter side in level-0 cells.
            let side = col(2)
                .mul_scalar(gw as f32)
                .min_pair(col(3).mul_scalar(gh as f32));
            for level in 1..self.nearest.len() {
                // Level `l`'s cell is `2^-l` of a level-0 cell: read it when that is no more
                // than half the side (so the coarser cell would be more), and it has a point.
                let finer = read(level);
                let take = side
                    .clone()
                    .lower_elem(2.0 / (1 << (level - 1)) as f32)
                    .bool_and(finer.clone().greater_elem(0.0));
                z = z.mask_where(take, finer);
            }
        }
        self.ln(z).reshape([b, n, 1]).detach()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn values(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_into_vec_as::<f32>().unwrap()
    }

    #[test]
    fn the_cell_under_the_centre_and_the_prior_elsewhere() {
        let device = Device::flex();
        // A 3 x 5 grid: points at cell (0, 0) 20 m, (0, 1) 10 m and (2, 4) 30 m.
        let mut nearest = vec![0.0f32; 15];
        nearest[0] = 20.0;
        nearest[1] = 10.0;
        nearest[14] = 30.0;
        let map = DepthMap::from_nearest(
            Tensor::from_data(TensorData::new(nearest, [1, 15]), &device),
            (3, 5),
            40f32.ln(),
        );
        // Centres in cells (0, 0), (0, 1), (1, 3), and outside the image (bottom right).
        let boxes = [[0.1, 0.1], [0.3, 0.2], [0.7, 0.5], [1.3, 1.2]]
            .iter()
            .flat_map(|[cx, cy]| [*cx, *cy, 0.1, 0.1])
            .collect::<Vec<f32>>();
        let got = values(
            map.at(Tensor::from_data(
                TensorData::new(boxes, [1, 4, 4]),
                &device,
            ))
            .exp(),
        );
        // (1, 3) has no point; the outside centre reads the border cell (2, 4).
        let want = [20.0, 10.0, 40.0, 30.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-3 * w, "{got:?} vs {want:?}");
        }
    }

    /// A box reads the coarsest level whose cell is at most half its shorter side, else the
    /// next coarser level with a point, else the prior.
    #[test]
    fn fine_levels_are_read_by_the_box_size() {
        let device = Device::flex();
        let t = |v: Vec<f32>, cells: usize| {
            Tensor::<2>::from_data(TensorData::new(v, [1, cells]), &device)
        };
        // A 2 x 2 grid, its 4 x 4 halves and 8 x 8 quarters; every box is centred at
        // (0.3, 0.3): level 0 cell (0, 0), level 1 (1, 1), level 2 (2, 2).
        let build = |l0: f32, l1: f32, l2: f32| {
            let mut half = vec![0.0; 16];
            half[5] = l1;
            let mut quarter = vec![0.0; 64];
            quarter[2 * 8 + 2] = l2;
            DepthMap::from_nearest(t(vec![l0, 0.0, 0.0, 0.0], 4), (2, 2), 40f32.ln())
                .with_fine_levels(vec![t(half, 16), t(quarter, 64)])
        };
        let read = |map: &DepthMap, w: f32, h: f32| -> f32 {
            let boxes =
                Tensor::<3>::from_data(TensorData::new(vec![0.3, 0.3, w, h], [1, 1, 4]), &device);
            values(map.at(boxes).exp())[0]
        };
        let map = build(30.0, 20.0, 10.0);
        // Shorter side 2 level-0 cells or more: level 0; 1..2: level 1; under 1: level 2.
        assert!((read(&map, 1.0, 1.0) - 30.0).abs() < 1e-3);
        assert!((read(&map, 0.9, 2.0) - 20.0).abs() < 1e-3);
        assert!((read(&map, 0.5, 0.5) - 20.0).abs() < 1e-3);
        assert!((read(&map, 0.3, 0.49) - 10.0).abs() < 1e-3);
        // Empty finer cells fall back to the next coarser level, then to the prior.
        assert!((read(&build(30.0, 20.0, 0.0), 0.3, 0.3) - 20.0).abs() < 1e-3);
        assert!((read(&build(30.0, 0.0, 0.0), 0.3, 0.3) - 30.0).abs() < 1e-3);
        assert!((read(&build(0.0, 0.0, 0.0), 0.3, 0.3) - 40.0).abs() < 1e-3);
        assert!((read(&build(30.0, 0.0, 10.0), 0.3, 0.3) - 10.0).abs() < 1e-3);
    }
}
