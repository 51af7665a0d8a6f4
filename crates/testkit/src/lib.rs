//! Test helpers shared by the model crates (dev-dependency only): seeded random tensors, a
//! relative closeness check, and a check that every trainable parameter received a non-zero
//! gradient.

use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use burn::tensor::Gradients;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded tensor of values uniform in `[lo, hi)`.
pub fn uniform<const D: usize>(
    shape: [usize; D],
    lo: f32,
    hi: f32,
    seed: u64,
    device: &Device,
) -> Tensor<D> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    let values: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Asserts `max |a − b| ≤ tol · max(1, max |b|)` over two tensors' values (same shape), naming
/// `what` and the worst difference when it fails.
pub fn assert_close(what: &str, a: TensorData, b: TensorData, tol: f32) {
    assert_eq!(a.shape(), b.shape(), "{what}: shapes");
    let a = a.convert::<f32>().try_to_vec::<f32>().expect("f32 data");
    let b = b.convert::<f32>().try_to_vec::<f32>().expect("f32 data");
    let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= tol * scale,
        "{what}: max difference {worst} (scale {scale})"
    );
}

/// [`assert_close`], and `a` not all zero (a kernel that writes nothing must not pass against
/// a reference that is zero too).
pub fn assert_close_nonzero(what: &str, a: TensorData, b: TensorData, tol: f32) {
    let nonzero = a.iter::<f32>().any(|x| x != 0.0);
    assert_close(what, a, b, tol);
    assert!(nonzero, "{what}: all zero");
}

/// The number of trainable float parameters visited, and the module paths of those whose
/// gradient is missing or all zero.
pub fn params_without_gradient<M: Module>(module: &M, grads: &Gradients) -> (usize, Vec<String>) {
    struct Check<'a> {
        grads: &'a Gradients,
        path: Vec<String>,
        seen: usize,
        bad: Vec<String>,
    }
    impl ModuleVisitor for Check<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            // Batch-norm running statistics are visited too, but are buffers, not parameters.
            if self
                .path
                .last()
                .is_some_and(|name| name.starts_with("running_"))
            {
                return;
            }
            self.seen += 1;
            let nonzero = param
                .val()
                .grad(self.grads)
                .map(|g| g.abs().max().into_scalar::<f32>() > 0.0)
                .unwrap_or(false);
            if !nonzero {
                self.bad
                    .push(format!("{} ({:?})", self.path.join("."), param.id));
            }
        }
    }
    let mut check = Check {
        grads,
        path: Vec::new(),
        seen: 0,
        bad: Vec::new(),
    };
    module.visit(&mut check);
    (check.seen, check.bad)
}
