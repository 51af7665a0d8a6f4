//! Small numeric helpers shared by the world generator, the scene and the sensor models.

use std::f64::consts::{PI, TAU};

/// An angle wrapped into `[-pi, pi)`.
pub(crate) fn wrap_pi(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

/// `floor(x)` as an integer, by truncation (saturating far outside the i64 range; NaN gives
/// 0): a single instruction on every x86-64, where `f64::floor` is a library call on the
/// baseline target (it needs SSE4.1), and the renderer and the noise tables floor per pixel.
#[inline]
pub(crate) fn ifloor(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

/// `ceil(x)` as an integer (saturating; NaN gives 0).
#[inline]
pub(crate) fn iceil(x: f64) -> i64 {
    -ifloor(-x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floors_and_ceilings_match_the_float_ones() {
        for x in [-2.5, -2.0, -0.1, 0.0, 0.1, 1.0, 1.9, 1e12, -1e12, 1e9 + 0.5] {
            assert_eq!(ifloor(x), x.floor() as i64, "{x}");
            assert_eq!(iceil(x), x.ceil() as i64, "{x}");
        }
        assert_eq!(ifloor(f64::NAN), 0);
    }

    #[test]
    fn angles_wrap_into_minus_pi_to_pi() {
        for (a, want) in [
            (0.0, 0.0),
            (PI, -PI),
            (3.0 * PI, -PI),
            (1.5 * PI, -0.5 * PI),
        ] {
            assert!((wrap_pi(a) - want).abs() < 1e-12, "{a}: {}", wrap_pi(a));
        }
        assert!((wrap_pi(7.0 * TAU + 0.5) - 0.5).abs() < 1e-9);
    }
}
