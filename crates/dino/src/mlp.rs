//! The small perceptron of DETR's box heads: `num_layers` linear layers with ReLU between.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

/// Configuration of an [`Mlp`].
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// Input features.
    pub d_input: usize,
    /// Hidden features of every inner layer.
    pub d_hidden: usize,
    /// Output features.
    pub d_output: usize,
    /// Number of linear layers (`>= 1`).
    pub num_layers: usize,
    /// Start the last layer at zero weight and bias (DINO's box heads: the first refinement
    /// is then the identity, the box stays its reference).
    #[config(default = false)]
    pub zero_last: bool,
}

impl MlpConfig {
    /// Builds the perceptron on `device`.
    ///
    /// # Panics
    /// If `num_layers == 0`.
    pub fn init(&self, device: &Device) -> Mlp {
        assert!(self.num_layers > 0, "mlp: needs at least one layer");
        let layers = (0..self.num_layers)
            .map(|i| {
                let d_in = if i == 0 { self.d_input } else { self.d_hidden };
                let d_out = if i + 1 == self.num_layers {
                    self.d_output
                } else {
                    self.d_hidden
                };
                let mut linear = LinearConfig::new(d_in, d_out).init(device);
                if self.zero_last && i + 1 == self.num_layers {
                    linear.weight = Param::from_tensor(Tensor::zeros([d_in, d_out], device));
                    linear.bias = Some(Param::from_tensor(Tensor::zeros([d_out], device)));
                }
                linear
            })
            .collect();
        Mlp { layers }
    }
}

/// `y = L_n(ReLU(… ReLU(L_1(x))))`, on the last axis: `[…, d_input] → […, d_output]`.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Applies the layers. See [`Mlp`].
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let last = self.layers.len() - 1;
        self.layers.iter().enumerate().fold(x, |x, (i, layer)| {
            let y = layer.forward(x);
            if i < last { relu(y) } else { y }
        })
    }
}

#[cfg(test)]
impl Mlp {
    /// The last layer's bias.
    pub(crate) fn last_bias(&self) -> Tensor<1> {
        let last = self.layers.last().expect("an mlp has a layer");
        last.bias.as_ref().expect("mlp layers have a bias").val()
    }

    /// The perceptron with its last layer at zero weight and bias `output`: it answers
    /// `output` for every input.
    pub(crate) fn with_constant_output(mut self, output: &[f32]) -> Self {
        let last = self.layers.last_mut().expect("an mlp has a layer");
        let device = last.weight.val().device();
        let [d_in, d_out] = last.weight.val().dims();
        assert_eq!(output.len(), d_out, "mlp: output width");
        last.weight = Param::from_tensor(Tensor::zeros([d_in, d_out], &device));
        last.bias = Some(Param::from_tensor(Tensor::<1>::from_floats(
            output, &device,
        )));
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stalefusion_testkit::uniform;

    #[test]
    fn shapes_and_zero_last() {
        let device = Device::flex();
        let x = uniform([2, 5, 6], -1.0, 1.0, 1, &device);
        let mlp = MlpConfig::new(6, 8, 3, 3).init(&device);
        assert_eq!(mlp.forward(x.clone()).dims(), [2, 5, 3]);
        let zero = MlpConfig::new(6, 8, 3, 3)
            .with_zero_last(true)
            .init(&device);
        let y = zero.forward(x);
        assert_eq!(y.abs().max().into_scalar::<f32>(), 0.0);
    }
}
