//! The perspective-view PointPillar encoder: PFN layers, masked max per pillar, stride-8 grid.

use burn::prelude::*;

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
        let pooled = masked_max(last.forward(x, mask.clone()), mask);
        let [_, _, c] = pooled.dims();
        pooled
            .reshape([b, self.grid_h, self.grid_w, c])
            .permute([0, 3, 1, 2])
    }

    /// Pillar grid `(rows, cols)`.
    pub fn grid(&self) -> (usize, usize) {
        (self.grid_h, self.grid_w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{params_without_gradient, uniform};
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
        // Both in inference (running statistics) and training (batch statistics) mode.
        for device in [Device::flex(), Device::flex().autodiff()] {
            let enc = config(vec![8, 16]).init(&device);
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
