//! Random draws and stateless hashes shared by the sensor models.

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

/// A zero-mean normal sample with standard deviation `sigma` (0 or invalid sigma: no draw, 0).
pub(crate) fn gauss(rng: &mut (impl Rng + ?Sized), sigma: f64) -> f64 {
    if sigma > 0.0 && sigma.is_finite() {
        let z: f64 = rng.sample(StandardNormal);
        z * sigma
    } else {
        0.0
    }
}

/// Bernoulli draw that tolerates any `p` (clamped to [0, 1]; 0 makes no draw).
pub(crate) fn chance(rng: &mut (impl Rng + ?Sized), p: f64) -> bool {
    if p > 0.0 {
        rng.random::<f64>() < p.min(1.0)
    } else {
        false
    }
}

/// A Poisson sample (Knuth's method, in chunks of 30 so large means do not underflow), capped
/// at `cap`.
pub(crate) fn poisson(rng: &mut (impl Rng + ?Sized), mean: f64, cap: usize) -> usize {
    if !(mean > 0.0 && mean.is_finite()) {
        return 0;
    }
    let mut n = 0;
    let mut left = mean;
    while left > 0.0 && n < cap {
        let chunk = left.min(30.0);
        left -= chunk;
        let limit = (-chunk).exp();
        let mut p = rng.random::<f64>();
        while p > limit && n < cap {
            n += 1;
            p *= rng.random::<f64>();
        }
    }
    n
}

/// A 64-bit mix of integers: deterministic per-pixel / per-cell noise without touching the
/// RNG stream.
pub(crate) use stalefusion_config::seed::splitmix64 as hash64;

/// Hash of a 2D integer cell and a salt, as a float in [0, 1).
pub(crate) fn cell_noise(i: i64, j: i64, salt: u64) -> f32 {
    let h = hash64((i as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7) ^ hash64(j as u64 ^ salt));
    (h >> 40) as f32 / (1u64 << 24) as f32
}
