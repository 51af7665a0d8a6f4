//! Deterministic hash noise for ground textures: no RNG state, so any point can be shaded in
//! any order (per pixel, in parallel) and always gets the same colour.

/// SplitMix64 finaliser.
#[inline]
pub(crate) fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// A hash of an integer cell and a salt as a float in `[0, 1)`.
#[inline]
pub(crate) fn hash_unit(i: i64, j: i64, salt: u64) -> f64 {
    let h = mix((i as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7) ^ mix((j as u64) ^ salt));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Smooth value noise in `[0, 1)`: hashed values on a `scale`-metre lattice, blended with a
/// smoothstep so there are no visible cell edges.
#[inline]
pub(crate) fn value(x: f64, y: f64, scale: f64, salt: u64) -> f64 {
    let (fx, fy) = (x / scale, y / scale);
    let (ix, iy) = (fx.floor(), fy.floor());
    let (tx, ty) = (fx - ix, fy - iy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (i, j) = (ix as i64, iy as i64);
    let a = hash_unit(i, j, salt);
    let b = hash_unit(i + 1, j, salt);
    let c = hash_unit(i, j + 1, salt);
    let d = hash_unit(i + 1, j + 1, salt);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}
