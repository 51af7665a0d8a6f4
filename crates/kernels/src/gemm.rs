//! `dst (+)= lhs × rhs` on single-precision strided matrices, on the `gemm` crate (the one
//! Flex's matmul runs), checked against the slices' bounds.
//!
//! Flex's `float_matmul` always writes a fresh row-major matrix. The convolution kernels need
//! two things it lacks: to accumulate into an existing matrix (a weight gradient summed over
//! tiles without a partial matrix per tile) and to write into strided places of a larger
//! buffer (a tile of a convolution's output). The operands' strides are free, so a caller can
//! also pick the orientation in which `gemm` packs the smaller operand.

/// A matrix view into a slice: element `(i, j)` at `offset + i·rs + j·cs`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Strided {
    /// Index of element `(0, 0)`.
    pub offset: usize,
    /// Stride between rows.
    pub rs: usize,
    /// Stride between columns.
    pub cs: usize,
}

impl Strided {
    /// A row-major `[_, cols]` matrix from `offset`.
    pub fn row_major(offset: usize, cols: usize) -> Self {
        Self {
            offset,
            rs: cols,
            cs: 1,
        }
    }

    /// A column-major `[rows, _]` matrix from `offset`.
    pub fn col_major(offset: usize, rows: usize) -> Self {
        Self {
            offset,
            rs: 1,
            cs: rows,
        }
    }

    /// One past the largest index of a `[rows, cols]` view (`offset` for an empty one).
    fn end(&self, rows: usize, cols: usize) -> usize {
        if rows == 0 || cols == 0 {
            return self.offset;
        }
        self.offset + (rows - 1) * self.rs + (cols - 1) * self.cs + 1
    }

    /// Asserts that a `[rows, cols]` view fits in `len` elements.
    fn check(&self, what: &str, rows: usize, cols: usize, len: usize) {
        let end = self.end(rows, cols);
        assert!(
            end <= len,
            "gemm: {what} [{rows}, {cols}] view ends at {end}, past its {len} elements"
        );
    }
}

/// `dst[m, n] = lhs[m, k] × rhs[k, n]`, or `dst += lhs × rhs` with `accumulate`, on the
/// calling thread (the callers run tiles in parallel themselves).
///
/// # Panics
/// If a view reaches past its slice, or if `dst`'s view maps two elements to one place.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    [m, n, k]: [usize; 3],
    dst: &mut [f32],
    d: Strided,
    accumulate: bool,
    lhs: &[f32],
    l: Strided,
    rhs: &[f32],
    r: Strided,
) {
    if m == 0 || n == 0 {
        return;
    }
    d.check("dst", m, n, dst.len());
    l.check("lhs", m, k, lhs.len());
    r.check("rhs", k, n, rhs.len());
    // Distinct elements in distinct places: one stride at least the other's span.
    let distinct = (m == 1 || d.rs > 0)
        && (n == 1 || d.cs > 0)
        && (m == 1 || n == 1 || d.rs >= d.cs * n || d.cs >= d.rs * m);
    assert!(
        distinct,
        "gemm: dst view {d:?} of [{m}, {n}] overlaps itself"
    );
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[d.offset + i * d.rs + j * d.cs] = 0.0;
                }
            }
        }
        return;
    }
    let signed = |s: usize| s as isize;
    // SAFETY: every element the call reads or writes is inside its slice (checked above; the
    // views' largest indices are `end - 1`), `dst` is exclusively borrowed and its elements do
    // not overlap, `lhs` and `rhs` are shared borrows that cannot alias `dst`, and the call
    // runs on this thread (`Parallelism::None`), so nothing outlives the borrows.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(d.offset),
            signed(d.cs),
            signed(d.rs),
            accumulate,
            lhs.as_ptr().add(l.offset),
            signed(l.cs),
            signed(l.rs),
            rhs.as_ptr().add(r.offset),
            signed(r.cs),
            signed(r.rs),
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `lhs × rhs` by the definition, in `f64`.
    fn reference(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
        let mut out = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k)
                    .map(|p| f64::from(a[i * k + p]) * f64::from(b[p * n + j]))
                    .sum();
            }
        }
        out
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 / 500.0 - 1.0
            })
            .collect()
    }

    /// Every orientation of every operand, into a strided tile of a larger buffer, written and
    /// accumulated, against the definition.
    #[test]
    fn strided_products_and_accumulation_match_the_definition() {
        let (m, n, k) = (37, 21, 50);
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let want = reference(m, n, k, &a, &b);
        // Column-major copies of `a` and `b`.
        let a_t: Vec<f32> = (0..m * k).map(|x| a[(x % m) * k + x / m]).collect();
        let b_t: Vec<f32> = (0..k * n).map(|x| b[(x % k) * n + x / k]).collect();
        let lhs = [
            (&a, Strided::row_major(0, k)),
            (&a_t, Strided::col_major(0, m)),
        ];
        let rhs = [
            (&b, Strided::row_major(0, n)),
            (&b_t, Strided::col_major(0, k)),
        ];
        // A [m, n] tile at (3, 5) of a row-major [m + 6, n + 9] buffer, and a column-major one.
        let (rows, cols) = (m + 6, n + 9);
        let dsts = [
            Strided::row_major(3 * cols + 5, cols),
            Strided::col_major(5 * rows + 3, rows),
        ];
        for (la, lv) in lhs {
            for (rb, rv) in rhs {
                for dv in dsts {
                    let mut dst = vec![7.0f32; rows * cols];
                    gemm([m, n, k], &mut dst, dv, false, la, lv, rb, rv);
                    gemm([m, n, k], &mut dst, dv, true, la, lv, rb, rv);
                    for i in 0..m {
                        for j in 0..n {
                            let got = f64::from(dst[dv.offset + i * dv.rs + j * dv.cs]);
                            let expect = 2.0 * want[i * n + j];
                            assert!((got - expect).abs() < 1e-4, "({i}, {j}): {got} vs {expect}");
                        }
                    }
                    // Nothing outside the tile is touched.
                    let inside = |x: usize| {
                        (0..m).any(|i| (0..n).any(|j| dv.offset + i * dv.rs + j * dv.cs == x))
                    };
                    assert!(
                        (0..dst.len())
                            .filter(|&x| !inside(x))
                            .all(|x| dst[x] == 7.0)
                    );
                }
            }
        }
    }

    #[test]
    fn an_empty_inner_dimension_writes_zeros_or_keeps_the_sum() {
        let mut dst = vec![3.0f32; 6];
        // Accumulating an empty product keeps the 3s; writing it gives zeros.
        for (accumulate, want) in [(true, 3.0), (false, 0.0)] {
            let (d, l) = (Strided::row_major(0, 3), Strided::row_major(0, 0));
            gemm([2, 3, 0], &mut dst, d, accumulate, &[], l, &[], d);
            assert_eq!(dst, [want; 6]);
        }
    }

    #[test]
    #[should_panic(expected = "past its")]
    fn a_view_past_its_slice_panics() {
        let mut dst = vec![0.0f32; 4];
        let a = vec![1.0f32; 4];
        let b = vec![1.0f32; 3];
        gemm(
            [2, 2, 2],
            &mut dst,
            Strided::row_major(0, 2),
            false,
            &a,
            Strided::row_major(0, 2),
            &b,
            Strided::row_major(0, 2),
        );
    }
}
