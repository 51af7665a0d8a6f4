//! Deterministic hash noise for ground textures: no RNG state, so any point can be shaded in
//! any order (per pixel, in parallel) and always gets the same colour.

use stalefusion_config::seed::splitmix64;

use crate::num::ifloor;

/// A hash of an integer cell and a salt as a float in `[0, 1)`.
#[inline]
pub(crate) fn hash_unit(i: i64, j: i64, salt: u64) -> f64 {
    // One finaliser round over a linear combination: plenty for texture noise, and cheap
    // enough to call several times per pixel.
    let h = splitmix64(
        (i as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7)
            ^ (j as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
            ^ salt,
    );
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// `x` modulo `p` in `[0, p)` (`p > 0`), without the slow `fmod` behind `f64::rem_euclid`.
#[inline]
pub(crate) fn wrap_mod(x: f64, p: f64) -> f64 {
    x - ifloor(x / p) as f64 * p
}

/// Side of the tiling noise table (a power of two).
const TEX: usize = 256;

/// A tiling table of random bytes, for fast lattice noise: the lookups the ground shader makes
/// per pixel cost a few loads instead of several hash rounds. Distinct `layer`s read the table
/// at distinct shifts, so they are uncorrelated over the tile (256 cells, e.g. 1.3 km at 5 m).
#[derive(Clone)]
pub(crate) struct Texture {
    /// A fixed-size array, so the masked indices need no bounds checks.
    table: Box<[u8; TEX * TEX]>,
}

impl Texture {
    pub(crate) fn new(salt: u64) -> Self {
        let mut table = Box::new([0u8; TEX * TEX]);
        for (k, v) in table.iter_mut().enumerate() {
            *v = (splitmix64(salt ^ (k as u64).wrapping_mul(0x9E37_79B9)) >> 56) as u8;
        }
        Self { table }
    }

    #[inline]
    fn at(&self, i: i64, j: i64, layer: i64) -> f32 {
        let m = TEX - 1;
        let (i, j) = ((i + layer * 97) as usize & m, (j + layer * 61) as usize & m);
        self.table[j * TEX + i] as f32 * (1.0 / 255.0)
    }

    /// Value of lattice cell `(floor(x * inv_scale), floor(y * inv_scale))`, in `[0, 1]`.
    #[inline]
    pub(crate) fn cell(&self, x: f64, y: f64, inv_scale: f64, layer: i64) -> f32 {
        self.at(ifloor(x * inv_scale), ifloor(y * inv_scale), layer)
    }

    /// Smooth value noise in `[0, 1]` on a `1 / inv_scale`-metre lattice.
    #[inline]
    pub(crate) fn value(&self, x: f64, y: f64, inv_scale: f64, layer: i64) -> f32 {
        let (fx, fy) = (x * inv_scale, y * inv_scale);
        let (i, j) = (ifloor(fx), ifloor(fy));
        let (tx, ty) = ((fx - i as f64) as f32, (fy - j as f64) as f32);
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let a = self.at(i, j, layer);
        let b = self.at(i + 1, j, layer);
        let c = self.at(i, j + 1, layer);
        let d = self.at(i + 1, j + 1, layer);
        let top = a + (b - a) * sx;
        let bottom = c + (d - c) * sx;
        top + (bottom - top) * sy
    }
}

impl std::fmt::Debug for Texture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Texture({TEX}x{TEX})")
    }
}
