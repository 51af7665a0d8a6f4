//! The encoding of 3D boxes and velocities that the 3D head regresses (and the criterion's
//! 3D L1 loss compares).
//!
//! A raw box in the camera frame at `T_C` (OpenCV axes: x right, y down, z forward; metres,
//! m/s) `[x, y, z, l, w, h, sin ry, cos ry, vx, vy, vz]` is encoded as
//!
//! `[x/z, y/z, ln z, ln l, ln w, ln h, sin ry, cos ry, vx/s_v, vy/s_v, vz/s_v]`
//!
//! with `s_v` = [`VELOCITY_SCALE`]: the centre as its normalized image-plane direction and log
//! depth (so the error in depth is relative), log sizes, the KITTI `rotation_y` as a unit
//! vector (no wrap-around) and velocities scaled to about unit range. Depth and sizes are
//! clamped to [`MIN_DEPTH`] and [`MIN_SIZE`] first so that the logarithms stay finite.

use burn::tensor::Tensor;

use crate::output::BOX3_ENCODED;

/// Velocity scale `s_v` (m/s): encoded velocities are `v / s_v`.
pub const VELOCITY_SCALE: f32 = 10.0;

/// Smallest depth `z` (m) that is encoded; closer centres are clamped to it (the camera
/// model's own minimum projection depth).
pub const MIN_DEPTH: f32 = 0.05;

/// Smallest box extent (m) that is encoded; smaller ones are clamped to it.
pub const MIN_SIZE: f32 = 0.01;

/// A raw 3D box and velocity `[x, y, z, l, w, h, sin ry, cos ry, vx, vy, vz]` → its encoding
/// `[x/z, y/z, ln z, ln l, ln w, ln h, sin ry, cos ry, vx/s_v, vy/s_v, vz/s_v]`.
pub fn encode(raw: [f32; BOX3_ENCODED]) -> [f32; BOX3_ENCODED] {
    let [x, y, z, l, w, h, s, c, vx, vy, vz] = raw;
    let z = z.max(MIN_DEPTH);
    [
        x / z,
        y / z,
        z.ln(),
        l.max(MIN_SIZE).ln(),
        w.max(MIN_SIZE).ln(),
        h.max(MIN_SIZE).ln(),
        s,
        c,
        vx / VELOCITY_SCALE,
        vy / VELOCITY_SCALE,
        vz / VELOCITY_SCALE,
    ]
}

/// An encoding (e.g. a prediction) → the raw box `[x, y, z, l, w, h, sin ry, cos ry, vx, vy,
/// vz]`. The predicted `(sin ry, cos ry)` is renormalized to a unit vector (a zero vector gives
/// `ry = 0`), so `ry = atan2(sin, cos)` of the result is the predicted angle.
pub fn decode(enc: [f32; BOX3_ENCODED]) -> [f32; BOX3_ENCODED] {
    let [u, v, ln_z, ln_l, ln_w, ln_h, s, c, vx, vy, vz] = enc;
    let z = ln_z.exp();
    let norm = s.hypot(c);
    let (s, c) = if norm > f32::MIN_POSITIVE && norm.is_finite() {
        (s / norm, c / norm)
    } else {
        (0.0, 1.0)
    };
    [
        u * z,
        v * z,
        z,
        ln_l.exp(),
        ln_w.exp(),
        ln_h.exp(),
        s,
        c,
        vx * VELOCITY_SCALE,
        vy * VELOCITY_SCALE,
        vz * VELOCITY_SCALE,
    ]
}

/// KITTI `rotation_y` (radians, `-π..=π`) of a raw or encoded box: `atan2(sin ry, cos ry)`.
pub fn rotation_y(b: &[f32; BOX3_ENCODED]) -> f32 {
    b[6].atan2(b[7])
}

/// [`encode`] of raw boxes `[N, 11]`, as a tensor op on any device (the same clamps).
pub fn encode_tensor(raw: Tensor<2>) -> Tensor<2> {
    let col = |i: usize, n: usize| raw.clone().narrow(1, i, n);
    let z = col(2, 1).clamp_min(MIN_DEPTH);
    Tensor::cat(
        vec![
            col(0, 2) / z.clone(),
            z.log(),
            col(3, 3).clamp_min(MIN_SIZE).log(),
            col(6, 2),
            col(8, 3).div_scalar(VELOCITY_SCALE),
        ],
        1,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, TensorData};

    fn assert_close(got: &[f32], want: &[f32], tol: f32) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= tol, "[{i}]: {g} vs {w}");
        }
    }

    #[test]
    fn known_values() {
        let ry = 0.5f32;
        let raw = [
            2.0,
            -1.0,
            10.0,
            4.0,
            2.0,
            1.5,
            ry.sin(),
            ry.cos(),
            5.0,
            0.0,
            -10.0,
        ];
        let want = [
            0.2,
            -0.1,
            10f32.ln(),
            4f32.ln(),
            2f32.ln(),
            1.5f32.ln(),
            ry.sin(),
            ry.cos(),
            0.5,
            0.0,
            -1.0,
        ];
        assert_close(&encode(raw), &want, 1e-6);
        assert!((rotation_y(&raw) - ry).abs() < 1e-6);
    }

    #[test]
    fn round_trip() {
        for (i, ry) in [-3.0f32, -1.2, 0.0, 0.7, 3.1].into_iter().enumerate() {
            let i = i as f32;
            let raw = [
                -3.0 + i,
                1.5,
                4.0 + 7.0 * i,
                0.6 + i,
                0.5,
                1.7,
                ry.sin(),
                ry.cos(),
                -2.0 * i,
                0.1,
                12.0,
            ];
            let back = decode(encode(raw));
            assert_close(&back, &raw, 1e-5 * raw[2]);
            assert!((rotation_y(&back) - ry).abs() < 1e-5);
        }
    }

    #[test]
    fn decode_renormalizes_the_angle_and_guards_degenerate_input() {
        let mut enc = encode([0.0, 0.0, 5.0, 1.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        enc[6] = 0.3;
        enc[7] = -0.4;
        let raw = decode(enc);
        assert_close(&raw[6..8], &[0.6, -0.8], 1e-6);
        enc[6] = 0.0;
        enc[7] = 0.0;
        assert_close(&decode(enc)[6..8], &[0.0, 1.0], 0.0);
        // Depth and sizes at or below zero still encode to finite values.
        let e = encode([1.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        assert!(e.iter().all(|v| v.is_finite()), "{e:?}");
        assert!((e[2] - MIN_DEPTH.ln()).abs() < 1e-6);
    }

    #[test]
    fn tensor_encoding_matches_host() {
        let raws = [
            [2.0, -1.0, 10.0, 4.0, 2.0, 1.5, 0.6, 0.8, 5.0, 0.0, -10.0],
            [0.3, 0.2, 0.01, 0.0, 0.4, 0.9, -1.0, 0.0, 0.0, 1.0, 2.0],
        ];
        let flat: Vec<f32> = raws.iter().flatten().copied().collect();
        let device = Device::flex();
        let t = Tensor::<2>::from_data(TensorData::new(flat, [2, BOX3_ENCODED]), &device);
        let got = encode_tensor(t)
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        let want: Vec<f32> = raws.iter().flat_map(|r| encode(*r)).collect();
        assert_close(&got, &want, 1e-5);
    }
}
