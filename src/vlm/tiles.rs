//! Shared pieces of the CPU's matrix products: operands as stored, output split into column
//! tasks over the rayon pool, and bf16 results made from f32 accumulator tiles (one rounding,
//! the bias added in f32 first, as PyTorch's fused `addmm`). MKL's GEMMs ([`super::mkl`]), its
//! packed weights ([`super::packed`]) and our own bf16 kernels ([`super::bf16`]) all fill such
//! tiles.

use half::bf16;
use rayon::prelude::*;

/// Columns of the output per parallel task when the output has few rows (decoding: a few rows
/// against a large weight): small enough to balance the threads.
pub(super) const COLS_PER_SMALL_TASK: usize = 256;
/// Up to this many rows an output counts as few.
pub(super) const FEW_ROWS: usize = 16;
/// Rows of a bf16 product's f32 accumulator tile per MKL call.
pub const TILE_ROWS: usize = 512;

/// A matrix operand in memory: row-major, or the transpose of a row-major matrix.
#[derive(Debug)]
pub struct Operand<'a, T> {
    pub data: &'a [T],
    /// Whether the matrix is stored transposed (its columns are contiguous).
    pub transposed: bool,
    /// Distance between consecutive stored rows.
    pub ld: usize,
}

impl<T> Clone for Operand<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Operand<'_, T> {}

/// The output, handed to parallel tasks that each write their own columns.
pub(super) struct OutPtr<T>(pub(super) *mut T);
impl<T> Clone for OutPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for OutPtr<T> {}
// SAFETY: every task writes only its own columns (see `bf16_tiles`, `Mkl::sgemm`).
unsafe impl<T: Send> Send for OutPtr<T> {}
unsafe impl<T: Send> Sync for OutPtr<T> {}

impl<T> OutPtr<T> {
    /// The output from element `i` on (a method, so closures capture the whole wrapper).
    ///
    /// # Safety
    /// `i` is within the output.
    pub(super) unsafe fn at(self, i: usize) -> *mut T {
        self.0.add(i)
    }
}

/// `v` rounded to the nearest bf16, ties to even, NaN kept quiet: the bits of `half`'s
/// `bf16::from_f32` (tested), without its branches, so that loops over many values vectorise
/// (storing a product's results, attention's softmax).
#[inline(always)]
pub fn round_bf16(v: f32) -> bf16 {
    let x = v.to_bits();
    let rounded = (x.wrapping_add(0x7FFF + ((x >> 16) & 1)) >> 16) as u16;
    let quiet_nan = ((x >> 16) | 0x40) as u16;
    bf16::from_bits(if v.is_nan() { quiet_nan } else { rounded })
}

/// `v` as an f32 (exact: a bf16 is an f32's upper half).
#[inline(always)]
pub fn widen_bf16(v: bf16) -> f32 {
    f32::from_bits((v.to_bits() as u32) << 16)
}

/// Columns per parallel task: one slice of `b` per thread for prompts (each thread's MKL call
/// packs only its slice, once), small slices for decoding's few rows (balance).
pub(super) fn cols_per_task(m: usize, n: usize) -> usize {
    if m <= FEW_ROWS {
        COLS_PER_SMALL_TASK
    } else {
        n.div_ceil(rayon::current_num_threads().max(1))
            .next_multiple_of(64)
    }
}

thread_local! {
    /// Each thread's f32 accumulator tile, kept between calls: a fresh one per call would be
    /// page-faulted and zeroed anew (tens of MB for a prompt's MLP).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A bf16 product `out (m, n)` made in column tasks (`tasks`: first column, columns) over the
/// current rayon pool, each task in row blocks of at most [`TILE_ROWS`]: `call(task, r0, rows,
/// tile)` fills the f32 tile (rows × the task's columns) for rows `r0..r0 + rows`, which is then
/// rounded once to bf16 into `out`, with the bias added in f32 first. `k` = 0 gives zeros.
/// A task's row blocks are made in order (`r0` = 0 first), one right after the other on the
/// same thread, so `call` may keep per-task work from its first block in thread-local storage.
pub(super) fn bf16_tiles(
    (m, n, k): (usize, usize, usize),
    tasks: &[(usize, usize)],
    bias: Option<&[f32]>,
    out: &mut [bf16],
    call: impl Fn(usize, usize, usize, &mut [f32]) + Sync,
) {
    assert!(out.len() >= m * n, "output too small");
    assert!(
        bias.is_none_or(|bias| bias.len() == n),
        "bias of the wrong length"
    );
    // Each task writes its own columns through a shared pointer: they must not overlap.
    let mut next_free = 0;
    for &(c0, cols) in tasks {
        assert!(
            c0 >= next_free && c0 + cols <= n,
            "column tasks overlap or leave the output"
        );
        next_free = c0 + cols;
    }
    let dst = OutPtr(out.as_mut_ptr());
    tasks
        .par_iter()
        .enumerate()
        .for_each(|(task, &(c0, cols))| {
            SCRATCH.with_borrow_mut(|tile| {
                // Row blocks bound the tile (and the memory each thread keeps) to
                // TILE_ROWS × cols; an unpacked `b` is packed again by each block, a few per cent.
                for r0 in (0..m).step_by(TILE_ROWS) {
                    let rows = TILE_ROWS.min(m - r0);
                    // Grown, never cleared: with beta = 0 MKL writes every element unread.
                    if tile.len() < rows * cols {
                        tile.resize(rows * cols, 0.0);
                    }
                    let tile = &mut tile[..rows * cols];
                    if k > 0 {
                        call(task, r0, rows, tile);
                    } else {
                        tile.fill(0.0);
                    }
                    for (i, row) in tile.chunks(cols).enumerate() {
                        // SAFETY: row r0 + i, columns c0..c0+cols of `out` are this task's
                        // (the tasks' columns do not overlap).
                        let dst = unsafe {
                            std::slice::from_raw_parts_mut(dst.at((r0 + i) * n + c0), cols)
                        };
                        match bias {
                            Some(bias) => {
                                for ((d, &v), &b) in dst.iter_mut().zip(row).zip(&bias[c0..]) {
                                    *d = round_bf16(v + b);
                                }
                            }
                            None => {
                                for (d, &v) in dst.iter_mut().zip(row) {
                                    *d = round_bf16(v);
                                }
                            }
                        }
                    }
                }
            })
        });
}

/// Whether an operand of `rows × cols` is laid out as MKL requires: rows at least as long as
/// what they store, and its elements within the slice.
pub(super) fn fits<T>(rows: usize, cols: usize, o: Operand<T>) -> bool {
    if rows == 0 || cols == 0 {
        return true; // nothing is read (no MKL call is made)
    }
    let stored_cols = if o.transposed { rows } else { cols };
    o.ld >= stored_cols && o.data.len() >= extent(rows, cols, o)
}

/// Elements an operand of `rows × cols` spans.
pub(super) fn extent<T>(rows: usize, cols: usize, o: Operand<T>) -> usize {
    let (stored_rows, stored_cols) = if o.transposed {
        (cols, rows)
    } else {
        (rows, cols)
    };
    if stored_rows == 0 {
        0
    } else {
        (stored_rows - 1) * o.ld + stored_cols
    }
}

/// The operand from its row `r` on.
pub(super) fn offset_rows<T>(o: Operand<'_, T>, r: usize) -> Operand<'_, T> {
    let at = if o.transposed { r } else { r * o.ld };
    Operand {
        data: &o.data[at..],
        ..o
    }
}

/// The operand from its column `c` on.
pub(super) fn offset_cols<T>(o: Operand<'_, T>, c: usize) -> Operand<'_, T> {
    let at = if o.transposed { c * o.ld } else { c };
    Operand {
        data: &o.data[at..],
        ..o
    }
}

/// Operands and exact results for the tests of every product kernel.
#[cfg(test)]
pub(super) mod test_support {
    use half::bf16;

    /// Deterministic bf16 values in [-1, 1), varied by `seed`.
    pub fn bf16_values(n: usize, seed: usize) -> Vec<bf16> {
        (0..n)
            .map(|i| bf16::from_f32(((i * 2654435761 + seed * 131) % 1000) as f32 / 500.0 - 1.0))
            .collect()
    }

    /// `a (m, k) · b` summed in f64 (exact for these sizes), `b` stored `(k, n)`, or `(n, k)`
    /// when `b_t`: what every kernel is held to, whatever its summation order.
    pub fn exact_product(
        (m, n, k): (usize, usize, usize),
        a: &[bf16],
        b: &[bf16],
        b_t: bool,
    ) -> Vec<f64> {
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k)
                    .map(|p| {
                        let bv = if b_t { b[j * k + p] } else { b[p * n + j] };
                        a[i * k + p].to_f64() * bv.to_f64()
                    })
                    .sum();
            }
        }
        c
    }

    /// Asserts that `got`, a bf16 product `a (m, k) · b + bias` (`b` as in [`exact_product`]),
    /// is within one bf16 unit in the last place of the exact sums: each sum rounded once to
    /// bf16, whatever the kernel's summation order. `what` names the case in a failure.
    pub fn assert_bf16_product(
        (m, n, k): (usize, usize, usize),
        (a, b, b_t): (&[bf16], &[bf16], bool),
        bias: &[f32],
        got: &[bf16],
        what: &str,
    ) {
        let want = exact_product((m, n, k), a, b, b_t);
        for (i, (got, want)) in got.iter().zip(&want).enumerate() {
            let want = want + bias[i % n] as f64;
            let ulp = (bf16::from_f64(want.abs()).to_f64() / 128.0).max(1e-3);
            assert!(
                (got.to_f64() - want).abs() <= ulp,
                "m={m} n={n} k={k} {what} at {i}: {got} vs {want}"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_to_bf16_has_the_bits_of_half() {
        // Every pattern of the 17 bits rounding reads (the 16 dropped ones and the lowest kept),
        // under high bits from zero, subnormals, ordinary values, the largest finite, infinity
        // and NaN, both signs; then a sweep of the whole range.
        let highs = [
            0x0000, 0x0001, 0x0040, 0x3F80, 0x3FFF, 0x4B00, 0x7F7F, 0x7F80, 0x7FC0, 0x7FFE,
        ];
        let mut patterns: Vec<u32> = Vec::new();
        for sign in [0u32, 0x8000] {
            for &high in &highs {
                let high = ((sign | high) & !1) << 16;
                patterns.extend((0..1u32 << 17).map(|low| high | low));
            }
        }
        patterns.extend((0..u32::MAX / 65_537).map(|i| i * 65_537));
        for x in patterns {
            let v = f32::from_bits(x);
            assert_eq!(
                round_bf16(v).to_bits(),
                bf16::from_f32(v).to_bits(),
                "{x:#010x}"
            );
        }
        // Widening is exact; only a signalling NaN differs (half quiets it, a NaN either way).
        for b in 0..=u16::MAX {
            let v = bf16::from_bits(b);
            let (ours, theirs) = (widen_bf16(v), v.to_f32());
            assert!(
                ours.to_bits() == theirs.to_bits() || (ours.is_nan() && theirs.is_nan()),
                "{b:#06x}"
            );
        }
    }
}
