//! The perspective-view PointPillar encoder: PFN layers, masked max per pillar, stride-8 grid.

use burn::prelude::*;
use burn::tensor::IndexingUpdateOp;

use crate::error::PillarsConfigError;
use crate::pfn::{PfnLayer, PfnLayerConfig, masked_max};

/// Configuration of a [`PillarEncoder`] (one per modality: LiDAR, radar).
#[derive(Config, Debug)]
pub struct PillarEncoderConfig {
    /// Augmented features per point (`D`).
    pub in_features: usize,
    /// Output width of each PFN layer; the last one is the encoder's channel count `C`.
    /// PointPillars uses `[64]`; small models e.g. `[32]` or `[32, 64]`.
    #[config(default = "vec![32]")]
    pub widths: Vec<usize>,
    /// Pillar grid rows, `H/8` of the camera image.
    pub grid_h: usize,
    /// Pillar grid columns, `W/8` of the camera image.
    pub grid_w: usize,
    /// Fixed factor per input feature, applied before the first layer, so that every feature
    /// enters at a comparable scale (metres and seconds differ by orders of magnitude; see
    /// docs/data.md). Empty: the features as they come.
    #[config(default = "Vec::new()")]
    pub input_scale: Vec<f32>,
    /// Batch-norm statistics over the real points only (PointPillars' PFN): the padding,
    /// most of the dense `[B, P, N]` rows, then neither shifts the statistics nor costs a
    /// linear map. `false`: over every row, the padding as zeros.
    #[config(default = false)]
    pub real_point_norm: bool,
}

impl PillarEncoderConfig {
    /// Checks the configuration; [`init`](Self::init) panics with this error otherwise.
    pub fn validate(&self) -> Result<(), PillarsConfigError> {
        if self.in_features == 0 {
            return Err(PillarsConfigError::NoInputFeatures);
        }
        if self.widths.is_empty() {
            return Err(PillarsConfigError::NoLayers);
        }
        if let Some(layer) = self.widths.iter().position(|&w| w == 0) {
            return Err(PillarsConfigError::ZeroWidth { layer });
        }
        if self.grid_h == 0 || self.grid_w == 0 {
            return Err(PillarsConfigError::EmptyGrid {
                grid_h: self.grid_h,
                grid_w: self.grid_w,
            });
        }
        if !self.input_scale.is_empty() && self.input_scale.len() != self.in_features {
            return Err(PillarsConfigError::InputScale {
                got: self.input_scale.len(),
                in_features: self.in_features,
            });
        }
        Ok(())
    }

    /// Output channel count `C` (the last PFN width).
    pub fn out_channels(&self) -> usize {
        self.widths.last().copied().unwrap_or(0)
    }

    /// Number of pillars `P = grid_h · grid_w`.
    pub fn num_pillars(&self) -> usize {
        self.grid_h * self.grid_w
    }

    /// Builds the encoder on `device`.
    ///
    /// # Panics
    /// If [`validate`](Self::validate) fails.
    pub fn init(&self, device: &Device) -> PillarEncoder {
        if let Err(err) = self.validate() {
            panic!("{err}");
        }
        // A layer after the first sees its predecessor's per-point features concatenated with
        // their pillar max (PointPillars' PFN stacking), hence twice the previous width.
        let layers = self
            .widths
            .iter()
            .enumerate()
            .map(|(i, &w)| {
                let input = if i == 0 {
                    self.in_features
                } else {
                    2 * self.widths[i - 1]
                };
                PfnLayerConfig::new(input, w).init(device)
            })
            .collect();
        PillarEncoder {
            layers,
            grid_h: self.grid_h,
            grid_w: self.grid_w,
            input_scale: self.input_scale.clone(),
            real_point_norm: self.real_point_norm,
        }
    }
}

/// Perspective-view PointPillar encoder.
///
/// For PFN layers `f_1 … f_K` and pillar max `m(x) = max over the pillar's real points`:
/// `x_1 = f_1(points)`, `x_{k+1} = f_{k+1}([x_k, m(x_k)])` (the max broadcast back to every
/// point), output `m(x_K)` written into the grid: `[B, P, N, D]` + mask `[B, P, N]` →
/// `[B, C, H/8, W/8]`. Padded points never influence the output (their features are zeroed
/// before every linear map and excluded from every max) and an empty pillar outputs exactly
/// zero.
#[derive(Module, Debug)]
pub struct PillarEncoder {
    layers: Vec<PfnLayer>,
    grid_h: usize,
    grid_w: usize,
    /// [`PillarEncoderConfig::input_scale`]: a constant of the config, not a weight.
    #[module(skip)]
    input_scale: Vec<f32>,
    real_point_norm: bool,
}

impl PillarEncoder {
    /// Encodes the pillars; see [`PillarEncoder`].
    ///
    /// `points: [B, P, N, D]` with `P = grid_h · grid_w` row-major, `mask: [B, P, N]` with 1 for
    /// a real point and 0 for padding. Returns `[B, C, grid_h, grid_w]`.
    ///
    /// # Panics
    /// If `P` does not match the grid or the mask shape does not match the points.
    pub fn forward(&self, points: Tensor<4>, mask: Tensor<3>) -> Tensor<4> {
        let [b, p, n, _d] = points.dims();
        assert_eq!(
            p,
            self.grid_h * self.grid_w,
            "pillar encoder: {p} pillars for a {} x {} grid",
            self.grid_h,
            self.grid_w
        );
        assert_eq!(mask.dims(), [b, p, n], "pillar encoder: mask shape");

        let points = if self.input_scale.is_empty() {
            points
        } else {
            let scale = Tensor::<1>::from_floats(self.input_scale.as_slice(), &points.device());
            points * scale.reshape([1, 1, 1, _d])
        };
        let pooled = if self.real_point_norm {
            self.forward_real_rows(points, mask)
        } else {
            self.forward_dense(points, mask)
        };
        let [_, _, c] = pooled.dims();
        pooled
            .reshape([b, self.grid_h, self.grid_w, c])
            .permute([0, 3, 1, 2])
    }

    /// Every `[B, P, N]` row through every layer, the padding zeroed: `[B, P, C]`.
    fn forward_dense(&self, points: Tensor<4>, mask: Tensor<3>) -> Tensor<3> {
        let [b, p, n, _] = points.dims();
        let (last, hidden) = self
            .layers
            .split_last()
            .expect("a validated encoder has at least one layer");
        let mut x = points;
        for layer in hidden {
            let y = layer.forward(x, mask.clone());
            let [_, _, _, c] = y.dims();
            let pooled = masked_max(y.clone(), mask.clone())
                .unsqueeze_dim::<4>(2)
                .expand([b, p, n, c]);
            x = Tensor::cat(vec![y, pooled], 3);
        }
        masked_max(last.forward(x, mask.clone()), mask)
    }

    /// The real points alone through the layers (so the batch norm sees only them), scattered
    /// back into the dense layout for the pillar max: `[B, P, C]`, zero for empty pillars.
    fn forward_real_rows(&self, points: Tensor<4>, mask: Tensor<3>) -> Tensor<3> {
        let [b, p, n, d] = points.dims();
        let device = points.device();
        let rows = b * p * n;
        let real = mask
            .clone()
            .reshape([rows])
            .greater_elem(0.5)
            .nonzero()
            .into_iter()
            .next()
            .unwrap_or_else(|| Tensor::empty([0], &device));
        if real.dims()[0] == 0 {
            // No point at all: every pillar is empty (and a batch norm of nothing is NaN).
            return Tensor::zeros([b, p, self.out_channels()], &device);
        }
        let dense = |y: Tensor<2>| {
            let [_, c] = y.dims();
            Tensor::<2>::zeros([rows, c], &device)
                .select_assign(0, real.clone(), y, IndexingUpdateOp::Add)
                .reshape([b, p, n, c])
        };
        let (last, hidden) = self
            .layers
            .split_last()
            .expect("a validated encoder has at least one layer");
        let mut x = points.reshape([rows, d]).select(0, real.clone());
        for layer in hidden {
            let y = layer.forward_rows(x);
            let [_, c] = y.dims();
            let pooled = masked_max(dense(y.clone()), mask.clone())
                .unsqueeze_dim::<4>(2)
                .expand([b, p, n, c])
                .reshape([rows, c])
                .select(0, real.clone());
            x = Tensor::cat(vec![y, pooled], 1);
        }
        masked_max(dense(last.forward_rows(x)), mask)
    }

    /// Output channels `C`.
    pub fn out_channels(&self) -> usize {
        self.layers.last().map_or(0, PfnLayer::out_features)
    }

    /// Pillar grid `(rows, cols)`.
    pub fn grid(&self) -> (usize, usize) {
        (self.grid_h, self.grid_w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, params_without_gradient, uniform};
    use burn::nn::Relu;
    use burn::store::{BurnpackStore, ModuleSnapshot};

    const B: usize = 2;
    const GH: usize = 3;
    const GW: usize = 4;
    const N: usize = 5;
    const D: usize = 6;

    /// A mask with a mix of full, partial and empty pillars (pillars 1 and 6 are empty).
    fn mask(device: &Device) -> Tensor<3> {
        let p = GH * GW;
        let mut values = vec![0.0f32; B * p * N];
        for bi in 0..B {
            for pi in 0..p {
                let real = if pi == 1 || pi == 6 {
                    0
                } else {
                    1 + (bi + pi) % N
                };
                for ni in 0..real {
                    values[(bi * p + pi) * N + ni] = 1.0;
                }
            }
        }
        Tensor::from_data(TensorData::new(values, [B, p, N]), device)
    }

    fn config(widths: Vec<usize>) -> PillarEncoderConfig {
        PillarEncoderConfig::new(D, GH, GW).with_widths(widths)
    }

    #[test]
    fn output_shape_for_one_and_two_layers() {
        let device = Device::flex();
        for widths in [vec![32], vec![16, 24]] {
            let cfg = config(widths);
            let enc = cfg.init(&device);
            let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 1, &device);
            let out = enc.forward(points, mask(&device));
            assert_eq!(out.dims(), [B, cfg.out_channels(), GH, GW]);
        }
    }

    #[test]
    fn empty_pillars_are_exactly_zero() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let enc = config(vec![8, 16]).init(&device);
            let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 2, &device);
            let out = enc.forward(points, mask(&device));
            for (row, col) in [(0, 1), (1, 2)] {
                let cell: Vec<f32> = out
                    .clone()
                    .slice([0..B, 0..16, row..row + 1, col..col + 1])
                    .into_data()
                    .try_into_vec::<f32>()
                    .unwrap();
                assert!(cell.iter().all(|&v| v == 0.0), "{cell:?}");
            }
        }
    }

    #[test]
    fn padded_points_never_affect_the_output() {
        // Both in inference (running statistics) and training (batch statistics) mode, with
        // statistics over every row and over the real points.
        for (device, real) in [
            (Device::flex(), false),
            (Device::flex().autodiff(), false),
            (Device::flex(), true),
            (Device::flex().autodiff(), true),
        ] {
            let enc = config(vec![8, 16]).with_real_point_norm(real).init(&device);
            let m = mask(&device);
            let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 3, &device);
            // Padded points get large values that would win every max if they were counted.
            let junk = uniform([B, GH * GW, N, D], 50.0, 100.0, 4, &device);
            let padded = m.clone().lower_equal_elem(0.5).unsqueeze_dim::<4>(3);
            let changed = points
                .clone()
                .mask_where(padded.expand([B, GH * GW, N, D]), junk);
            let a = enc.forward(points, m.clone()).into_data();
            let b = enc.forward(changed, m).into_data();
            assert_eq!(a, b);
        }
    }

    /// The reference of a one-layer encoder with real-point statistics: Burn's linear, batch
    /// norm and ReLU on the real rows alone, the pillar max on the host.
    fn real_rows_reference(enc: &PillarEncoder, points: Tensor<4>, mask: Tensor<3>) -> Vec<f32> {
        let [b, p, n, d] = points.dims();
        let m: Vec<f32> = mask.into_data().try_into_vec().unwrap();
        let x: Vec<f32> = points.into_data().try_into_vec().unwrap();
        let real: Vec<usize> = (0..b * p * n).filter(|&i| m[i] > 0.5).collect();
        let rows: Vec<f32> = real
            .iter()
            .flat_map(|&i| x[i * d..(i + 1) * d].to_vec())
            .collect();
        let device = Device::flex().autodiff();
        let rows = Tensor::<2>::from_data(TensorData::new(rows, [real.len(), d]), &device);
        let layer = &enc.layers[0];
        let y = Relu::new().forward(layer.norm.forward(layer.linear.forward(rows)));
        let c = layer.out_features();
        let y: Vec<f32> = y.into_data().try_into_vec().unwrap();
        let mut out = vec![0.0f32; b * p * c];
        let mut seen = vec![false; b * p];
        for (k, &i) in real.iter().enumerate() {
            let pillar = i / n;
            for ch in 0..c {
                let v = y[k * c + ch];
                let o = &mut out[pillar * c + ch];
                *o = if seen[pillar] { o.max(v) } else { v };
            }
            seen[pillar] = true;
        }
        // [B, P, C] → [B, C, P] as the encoder writes its grid.
        let mut grid = vec![0.0f32; b * p * c];
        for bi in 0..b {
            for pi in 0..p {
                for ch in 0..c {
                    grid[(bi * c + ch) * p + pi] = out[(bi * p + pi) * c + ch];
                }
            }
        }
        grid
    }

    #[test]
    fn real_point_statistics_ignore_the_padding_rows() {
        let device = Device::flex().autodiff();
        let enc = config(vec![8]).with_real_point_norm(true).init(&device);
        let points = uniform([B, GH * GW, N, D], -1.0, 2.0, 11, &device);
        let got: Vec<f32> = enc
            .forward(points.clone(), mask(&device))
            .into_data()
            .try_into_vec()
            .unwrap();
        let want = real_rows_reference(&enc, points.clone(), mask(&device));
        assert_close(
            "real-point statistics",
            TensorData::new(got.clone(), [got.len()]),
            TensorData::new(want, [got.len()]),
            1e-5,
        );
        // Over every row (padding as zeros) the statistics, so the output, differ.
        let dense = config(vec![8]).init(&device);
        let dense = dense.load_record(enc.clone().into_record());
        let other: Vec<f32> = dense
            .forward(points, mask(&device))
            .into_data()
            .try_into_vec()
            .unwrap();
        let diff = got
            .iter()
            .zip(&other)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(diff > 1e-2, "padding rows changed nothing: {diff}");
    }

    #[test]
    fn no_point_at_all_gives_zeros_not_nan() {
        for device in [Device::flex(), Device::flex().autodiff()] {
            let enc = config(vec![8, 16]).with_real_point_norm(true).init(&device);
            let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 12, &device);
            let out = enc.forward(points, Tensor::zeros([B, GH * GW, N], &device));
            let v: Vec<f32> = out.into_data().try_into_vec().unwrap();
            assert!(v.iter().all(|&x| x == 0.0));
        }
    }

    #[test]
    fn input_scale_multiplies_each_feature() {
        let device = Device::flex();
        let scale: Vec<f32> = (0..D).map(|i| 0.5 + i as f32).collect();
        let plain = config(vec![8, 16]).init(&device);
        let scaled = config(vec![8, 16])
            .with_input_scale(scale.clone())
            .init(&device)
            .load_record(plain.clone().into_record());
        let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 13, &device);
        let by_hand = points.clone()
            * Tensor::<1>::from_floats(scale.as_slice(), &device).reshape([1, 1, 1, D]);
        assert_close(
            "scaled input",
            scaled.forward(points, mask(&device)).into_data(),
            plain.forward(by_hand, mask(&device)).into_data(),
            1e-6,
        );
        assert_eq!(
            config(vec![8])
                .with_input_scale(vec![1.0; D - 1])
                .validate(),
            Err(PillarsConfigError::InputScale {
                got: D - 1,
                in_features: D
            })
        );
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let device = Device::flex().autodiff();
        let cfg = config(vec![8, 16]);
        let enc = cfg.init(&device);
        let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 5, &device);
        let out = enc.forward(points, mask(&device));
        let weights = uniform([B, 16, GH, GW], -1.0, 1.0, 6, &device);
        let grads = (out * weights).sum().backward();
        let (seen, bad) = params_without_gradient(&enc, &grads);
        assert_eq!(seen, 2 * 3, "linear weight, gamma, beta per layer");
        assert!(bad.is_empty(), "no gradient: {bad:?}");
    }

    #[test]
    fn burnpack_round_trip_is_bit_exact() {
        let train = Device::flex().autodiff();
        let device = Device::flex();
        let cfg = config(vec![8, 16]);
        // One training forward moves the running statistics away from their initial values.
        let enc = cfg.init(&train);
        let _ = enc.forward(
            uniform([B, GH * GW, N, D], -1.0, 1.0, 7, &train),
            mask(&train),
        );
        let enc = enc.valid();

        let mut store = BurnpackStore::from_bytes(None);
        enc.save_into(&mut store).expect("save");
        let bytes = store.get_bytes().expect("bytes");

        let mut loaded = cfg.init(&device);
        let result = loaded
            .load_from(&mut BurnpackStore::from_bytes(Some(bytes)))
            .expect("load");
        assert!(result.is_success(), "{result:?}");
        assert!(result.missing.is_empty() && result.unused.is_empty());

        let points = uniform([B, GH * GW, N, D], -1.0, 1.0, 8, &device);
        let a = enc.forward(points.clone(), mask(&device)).into_data();
        let b = loaded.forward(points, mask(&device)).into_data();
        assert_eq!(a, b);
    }

    #[test]
    fn invalid_configs_are_errors() {
        assert_eq!(
            PillarEncoderConfig::new(0, 2, 2).validate(),
            Err(PillarsConfigError::NoInputFeatures)
        );
        assert_eq!(config(vec![]).validate(), Err(PillarsConfigError::NoLayers));
        assert_eq!(
            config(vec![8, 0]).validate(),
            Err(PillarsConfigError::ZeroWidth { layer: 1 })
        );
        assert!(matches!(
            PillarEncoderConfig::new(4, 0, 2).validate(),
            Err(PillarsConfigError::EmptyGrid { .. })
        ));
        assert!(config(vec![8]).validate().is_ok());
    }
}
