//! Zeroed buffers for the kernels' accumulators.

use rayon::prelude::*;

/// `len` zeros, written now, for a buffer that is then accumulated into (`+=`). The zeros of
/// `vec![0.0; len]` are fresh pages that the kernel maps to its shared zero page on the first
/// read; the write after it faults a second time to copy the page, and that fault flushes the
/// other cores' TLBs with an interrupt each (a sixth of the fusion neck's backward went to it).
/// Written zeros (in parallel, so that each page is first touched by a write) cost one fault
/// per page and no flush.
pub fn written_zeros(len: usize) -> Vec<f32> {
    let mut v: Vec<f32> = Vec::with_capacity(len);
    v.spare_capacity_mut()
        .par_chunks_mut(1 << 14)
        .for_each(|chunk| chunk.iter_mut().for_each(|x| _ = x.write(0.0)));
    // SAFETY: the first `len` elements (the whole spare capacity or more) were just written.
    unsafe { v.set_len(len) };
    v
}
