//! A depth map from the sensor points that starts the 3D head's log depth near the object
//! (`[head] depth_from_points`, [`crate::Center3d::Reference`] only).
//!
//! Without it every query's depth starts at one prior (`depth_prior_m`, the data's typical
//! depth) and the decoder must regress the whole distance from image features; the depth
//! error then dominates the BEV misses (docs/results.md). The map holds, per stride-8 cell,
//! the nearest point in that cell (the object in front wins over the background seen between
//! its points), and the prior where there is none; a query reads the cell under its initial
//! reference box's centre, and its layers refine from there. Only the cell itself: the
//! nearest point of its eight neighbours is most often the ground in front of the object
//! (`crates/data/examples/depth_prior.rs` on the benchmark: 14 m too near for cars at the
//! median, against 2.4 m for the cell alone, about half a car's length).

use burn::prelude::*;

/// `[B, gh·gw]` log depths per cell of a `gh x gw` grid, row-major (`p = row · gw + col`).
#[derive(Debug, Clone)]
pub struct DepthMap {
    /// `[B, gh·gw]` `ln z` (metres) per cell.
    pub ln_depth: Tensor<2>,
    /// `(gh, gw)`.
    pub grid: (usize, usize),
}

impl DepthMap {
    /// The map of each cell's nearest point, `nearest [B, gh·gw]` (metres, `0` where a cell
    /// has no point); cells without a point get `ln_prior`.
    pub fn from_nearest(nearest: Tensor<2>, grid: (usize, usize), ln_prior: f32) -> Self {
        let [_, p] = nearest.dims();
        let (gh, gw) = grid;
        assert_eq!(p, gh * gw, "depth map: {p} cells for a {gh} x {gw} grid");
        let empty = nearest.clone().lower_equal_elem(0.0);
        let ln_depth = nearest
            .clamp_min(crate::box3d::MIN_DEPTH)
            .log()
            .mask_fill(empty, ln_prior);
        Self { ln_depth, grid }
    }

    /// `[B, N, 1]` the log depth under the centres of `boxes [B, N, 4]` (`cx, cy, w, h` in
    /// `0..1`; centres outside the image read the nearest border cell).
    pub fn at(&self, boxes: Tensor<3>) -> Tensor<3> {
        let (gh, gw) = self.grid;
        let [b, n, _] = boxes.dims();
        let cell = |i: usize, size: usize| {
            boxes
                .clone()
                .narrow(2, i, 1)
                .reshape([b, n])
                .mul_scalar(size as f32)
                .floor()
                .int()
                .clamp(0, size as i64 - 1)
        };
        let index = cell(1, gh).mul_scalar(gw as i64) + cell(0, gw);
        self.ln_depth
            .clone()
            .gather(1, index)
            .reshape([b, n, 1])
            .detach()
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
}
