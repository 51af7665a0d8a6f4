//! Resampling shared by the image backbone and the fusion FPN, composed from Burn ops on
//! every backend.

use burn::prelude::*;

/// Nearest-neighbour 2x upsampling: `y[b, c, i, j] = x[b, c, ⌊i/2⌋, ⌊j/2⌋]`,
/// `[B, C, H, W] → [B, C, 2H, 2W]` (exact; built from reshape and expand, so its backward is a
/// plain sum).
pub fn upsample_nearest_2x(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1])
        .expand([b, c, h, 2, w, 2])
        .reshape([b, c, 2 * h, 2 * w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn upsample_repeats_each_pixel_2x2() {
        let device = Device::flex();
        let x = Tensor::<4>::from_data(
            TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [1, 1, 2, 2]),
            &device,
        );
        let y: Vec<f32> = upsample_nearest_2x(x).into_data().try_into_vec().unwrap();
        assert_eq!(
            y,
            [
                1., 1., 2., 2., 1., 1., 2., 2., 3., 3., 4., 4., 3., 3., 4., 4.
            ]
        );
    }
}
