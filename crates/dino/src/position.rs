//! Sine positional embeddings (of feature-map pixels and of reference boxes) and the
//! inverse-sigmoid box parametrization.
//!
//! - [`sine_embedding_2d`]: DETR's normalized 2D sine embedding of every pixel of an
//!   `H × W` map: `d/2` channels for `y`, `d/2` for `x`, each `[sin(u/T^{2i/(d/2)}),
//!   cos(u/T^{2i/(d/2)})]` interleaved, with `u = 2π (j + ½) / H` (pixel centres, as
//!   Deformable DETR's `- 0.5`). DINO uses temperature `T = 20` for the encoder
//!   ([`PIXEL_TEMPERATURE`]), DETR `10 000`.
//! - [`sine_embedding_boxes`]: DINO's `gen_sineembed_for_position` of a 4D reference box
//!   `(cx, cy, w, h)`: `d/2` channels per coordinate, `T = 10 000`, ordered `(y, x, w, h)`.
//! - [`inverse_sigmoid`]: `σ⁻¹(x) = ln(x / (1 − x))` with `x` clamped away from 0 and 1, the
//!   space in which boxes are refined.

use std::f32::consts::TAU;

use burn::prelude::*;

/// Temperature of the encoder's pixel sine embedding (DINO's `pe_temperatureH/W = 20`).
pub const PIXEL_TEMPERATURE: f32 = 20.0;

/// Temperature of the reference-box sine embedding (DINO's `gen_sineembed_for_position`).
pub const BOX_TEMPERATURE: f32 = 10_000.0;

/// The clamp of [`inverse_sigmoid`]: `x ∈ [EPS, 1 − EPS]`.
pub const INVERSE_SIGMOID_EPS: f32 = 1e-5;

/// `[H·W, d]` sine embedding of the pixels of an `H × W` map, row-major (host computed; it
/// depends on the shape only). See the [module docs](self).
///
/// # Panics
/// If `d` is not a multiple of 4.
pub fn sine_embedding_2d(
    height: usize,
    width: usize,
    d: usize,
    temperature: f32,
    device: &Device,
) -> Tensor<2> {
    assert!(
        d.is_multiple_of(4),
        "sine embedding: d = {d} is not a multiple of 4"
    );
    let half = d / 2;
    // One frequency per (sin, cos) pair: T^{2i/half}.
    let freqs: Vec<f32> = (0..half / 2)
        .map(|i| temperature.powf(2.0 * i as f32 / half as f32))
        .collect();
    let mut values = Vec::with_capacity(height * width * d);
    for y in 0..height {
        let uy = (y as f32 + 0.5) / height as f32 * TAU;
        for x in 0..width {
            let ux = (x as f32 + 0.5) / width as f32 * TAU;
            for u in [uy, ux] {
                for f in &freqs {
                    values.push((u / f).sin());
                    values.push((u / f).cos());
                }
            }
        }
    }
    Tensor::from_data(TensorData::new(values, [height * width, d]), device)
}

/// `[B, N, 2d]` sine embedding of the reference boxes `[B, N, 4]` `(cx, cy, w, h)` in `0..1`
/// (DINO's `gen_sineembed_for_position` with `d/2` channels per coordinate, order
/// `(y, x, w, h)`). Differentiable, though the decoder feeds it detached boxes.
///
/// # Panics
/// If `d` is not a multiple of 4.
pub fn sine_embedding_boxes(boxes: Tensor<3>, d: usize) -> Tensor<3> {
    assert!(
        d.is_multiple_of(4),
        "sine embedding: d = {d} is not a multiple of 4"
    );
    let [b, n, four] = boxes.dims();
    assert_eq!(four, 4, "sine embedding: boxes must end in (cx, cy, w, h)");
    let half = d / 2;
    let inv_freqs: Vec<f32> = (0..half / 2)
        .map(|i| 1.0 / BOX_TEMPERATURE.powf(2.0 * i as f32 / half as f32))
        .collect();
    let inv_freqs = Tensor::<1>::from_data(TensorData::new(inv_freqs, [half / 2]), &boxes.device())
        .reshape([1, 1, 1, half / 2]);
    // [B, N, 4, half/2] phases, then (sin, cos) interleaved → [B, N, 4, half].
    let phase = boxes.mul_scalar(TAU).unsqueeze_dim::<4>(3) * inv_freqs;
    let pairs: Tensor<5> = Tensor::stack(vec![phase.clone().sin(), phase.cos()], 4);
    let per_coord = pairs.reshape([b, n, 4, half]);
    // DINO's order is (y, x, w, h).
    let idx = Tensor::<1, Int>::from_data(
        TensorData::new(vec![1i64, 0, 2, 3], [4]),
        &per_coord.device(),
    );
    per_coord.select(2, idx).reshape([b, n, 2 * d])
}

/// `σ⁻¹(x) = ln(x / (1 − x))`, `x` clamped to `[ε, 1 − ε]` first ([`INVERSE_SIGMOID_EPS`]).
pub fn inverse_sigmoid<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let x = x.clamp(INVERSE_SIGMOID_EPS, 1.0 - INVERSE_SIGMOID_EPS);
    let one_minus = x.clone().neg().add_scalar(1.0);
    (x / one_minus).log()
}

/// Host-side [`inverse_sigmoid`] of one value.
pub fn inverse_sigmoid_f32(x: f32) -> f32 {
    let x = x.clamp(INVERSE_SIGMOID_EPS, 1.0 - INVERSE_SIGMOID_EPS);
    (x / (1.0 - x)).ln()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::activation::sigmoid;

    #[test]
    fn pixel_embedding_is_sin_cos_of_the_pixel_centre() {
        let device = Device::flex();
        let e = sine_embedding_2d(2, 4, 8, 20.0, &device);
        assert_eq!(e.dims(), [8, 8]);
        let v = e.into_data().try_to_vec::<f32>().unwrap();
        // Pixel (y = 1, x = 2): uy = 2π·1.5/2, ux = 2π·2.5/4; first pair of each half has
        // frequency 1, the second T^{1/2}.
        let (uy, ux) = (TAU * 0.75, TAU * 0.625);
        let row = &v[(4 + 2) * 8..(4 + 3) * 8];
        let t = 20f32.sqrt();
        let want = [
            uy.sin(),
            uy.cos(),
            (uy / t).sin(),
            (uy / t).cos(),
            ux.sin(),
            ux.cos(),
            (ux / t).sin(),
            (ux / t).cos(),
        ];
        for (a, b) in row.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{row:?} vs {want:?}");
        }
    }

    #[test]
    fn box_embedding_orders_y_x_w_h() {
        let device = Device::flex();
        let boxes = Tensor::<3>::from_data(
            TensorData::new(vec![0.1f32, 0.2, 0.3, 0.4], [1, 1, 4]),
            &device,
        );
        let e = sine_embedding_boxes(boxes, 8);
        assert_eq!(e.dims(), [1, 1, 16]);
        let v = e.into_data().try_to_vec::<f32>().unwrap();
        for (k, c) in [0.2f32, 0.1, 0.3, 0.4].into_iter().enumerate() {
            let u = c * TAU;
            let t = 10_000f32.powf(0.5);
            let want = [u.sin(), u.cos(), (u / t).sin(), (u / t).cos()];
            for (a, b) in v[4 * k..4 * k + 4].iter().zip(want) {
                assert!((a - b).abs() < 1e-6, "coordinate {k}: {v:?}");
            }
        }
    }

    #[test]
    fn inverse_sigmoid_inverts_sigmoid() {
        let device = Device::flex();
        let x =
            Tensor::<1>::from_data(TensorData::new(vec![-3.0f32, -0.5, 0.0, 2.0], [4]), &device);
        let back = inverse_sigmoid(sigmoid(x.clone()));
        let d = (back - x).abs().max().into_scalar::<f32>();
        assert!(d < 1e-5, "{d}");
        assert!((inverse_sigmoid_f32(0.5)).abs() < 1e-7);
    }
}
