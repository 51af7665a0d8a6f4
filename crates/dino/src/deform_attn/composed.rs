//! The reference: deformable attention composed from Burn tensor ops.

use burn::tensor::Tensor;
use burn::tensor::ops::GridSampleOptions;

use super::{Dims, LevelShapes};

/// Multi-scale deformable attention from Burn tensor ops: one `grid_sample_2d` per level
/// (bilinear, zero padding, `align_corners = false`), then the attention-weighted sum.
///
/// Works on every device and differentiates through Burn's autodiff. See the
/// [module docs](super) for shapes.
pub fn ms_deform_attn_composed(
    value: Tensor<4>,
    shapes: &LevelShapes,
    sampling_locations: Tensor<6>,
    attention_weights: Tensor<5>,
) -> Tensor<3> {
    let d = Dims::check(
        value.dims(),
        shapes,
        sampling_locations.dims(),
        attention_weights.dims(),
    );
    let (b, m, ch, q, p) = (d.batch, d.heads, d.channels, d.queries, d.points);

    // grid_sample's grid is in -1..1.
    let grid = sampling_locations.mul_scalar(2.0).sub_scalar(1.0);
    let mut sampled = Vec::with_capacity(d.levels);
    for (l, (&[h_l, w_l], &start)) in shapes.shapes().iter().zip(shapes.level_start()).enumerate() {
        // [B, H_l·W_l, M, C_h] -> [B·M, C_h, H_l, W_l]
        let value_l = value
            .clone()
            .narrow(1, start, h_l * w_l)
            .permute([0, 2, 3, 1])
            .reshape([b * m, ch, h_l, w_l]);
        // [B, Q, M, 1, P, 2] -> [B·M, Q, P, 2]
        let grid_l = grid
            .clone()
            .narrow(3, l, 1)
            .reshape([b, q, m, p, 2])
            .permute([0, 2, 1, 3, 4])
            .reshape([b * m, q, p, 2]);
        // [B·M, C_h, Q, P]
        sampled.push(value_l.grid_sample_2d(grid_l, GridSampleOptions::default()));
    }
    // [B·M, C_h, Q, L·P], level-major like the weights.
    let sampled = Tensor::cat(sampled, 3);
    // [B, Q, M, L, P] -> [B·M, 1, Q, L·P]
    let weights = attention_weights
        .permute([0, 2, 1, 3, 4])
        .reshape([b * m, 1, q, d.levels * p]);
    // [B·M, C_h, Q] -> [B, Q, M·C_h]
    (sampled * weights)
        .sum_dim(3)
        .reshape([b, m, ch, q])
        .permute([0, 3, 1, 2])
        .reshape([b, q, m * ch])
}
