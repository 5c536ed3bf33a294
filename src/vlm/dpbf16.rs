//! Prompt-sized bf16 products by AVX512_BF16's `vdpbf16ps`, on CPUs that have it (AMD Zen 4
//! and later, Intel Cooper Lake and later).
//!
//! `vdpbf16ps` multiplies 32 bf16 pairs and adds each pair's two products to one of 16 f32
//! sums: bf16 operands, f32 accumulation, as PyTorch's bf16 GEMM on these CPUs. Pairs run along
//! `k`, so the right-hand side is packed per task into panels of [`NR`] columns in which the
//! two values of a pair sit side by side (`[k/2][NR][2]`), and each left-hand pair is broadcast
//! as one 32-bit word to all lanes. A tile of [`MR`] rows × [`NR`] columns keeps its 24 sums in
//! registers while [`KC`] values of `k` pass; the panel's block of `k` (16 KiB) stays in the
//! first-level cache while every row block of the task's tile runs over it.
//!
//! The products of two bf16 values are exact in f32; only the summation order (and the flush
//! of subnormal values to zero, which `vdpbf16ps` does) differ from an f32 GEMM on widened
//! operands.

use half::bf16;
use rayon::prelude::*;

use super::tiles::{self, Operand, TILE_ROWS};

/// Columns per panel: two 16-lane registers.
const NR: usize = 32;
/// Rows per register tile: 12 × 2 sums take 24 of the 32 registers, leaving room for the two
/// panel registers and a broadcast.
const MR: usize = 12;
/// Values of `k` per cache block (an even number): a panel's block is NR × KC bf16 = 16 KiB.
const KC: usize = 256;
/// Packed right-hand-side values per task at most (4 MiB of bf16): enough tasks to balance the
/// threads, a bounded buffer per thread.
const SLICE_VALUES: usize = 1 << 21;

/// Whether this CPU runs `vdpbf16ps` (AVX512_BF16 with AVX-512F and BW).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

thread_local! {
    /// Each thread's packed right-hand-side slice, kept between calls.
    static PANELS: std::cell::RefCell<Vec<bf16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `out (m, n) = a (m, k) · b (k, n) + bias`, accumulated in f32 and rounded once to bf16.
/// Panics where [`available`] is false.
pub fn product(
    (m, n, k): (usize, usize, usize),
    a: Operand<bf16>,
    b: Operand<bf16>,
    bias: Option<&[f32]>,
    out: &mut [bf16],
) {
    assert!(
        available(),
        "vdpbf16ps products asked for on a CPU without them"
    );
    assert!(
        tiles::fits(m, k, a) && tiles::fits(k, n, b),
        "operands out of bounds"
    );
    if m == 0 || n == 0 {
        return; // nothing to write
    }
    let kp = k.next_multiple_of(2);
    let rows = pack_rows(m, k, a);
    let tasks = column_tasks(n, kp, rayon::current_num_threads().max(1));
    tiles::bf16_tiles((m, n, k), &tasks, bias, out, |task, r0, count, tile| {
        let (c0, cols) = tasks[task];
        PANELS.with_borrow_mut(|panels| {
            let len = cols.div_ceil(NR) * NR * kp;
            if panels.len() < len {
                panels.resize(len, bf16::ZERO);
            }
            let panels = &mut panels[..len];
            // Packed once per task: its later row blocks run right after on this thread.
            if r0 == 0 {
                pack_panels(b, c0, cols, k, panels);
            }
            let segment = &rows[(r0 / TILE_ROWS) * segment_len(kp)..][..packed_len(count, kp)];
            // SAFETY: the CPU has the instructions (asserted); `segment` holds the packed rows
            // r0..r0 + count, `panels` cols.div_ceil(NR) panels of kp, `tile` count × cols.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                tile_product(segment, count, (cols, kp), panels, tile)
            };
        })
    });
}

/// Packed values per full segment of [`TILE_ROWS`] rows: its blocks of [`MR`] rows, `kp` each.
fn segment_len(kp: usize) -> usize {
    packed_len(TILE_ROWS, kp)
}

/// Packed values for `rows` rows of one segment: whole blocks of [`MR`] rows.
fn packed_len(rows: usize, kp: usize) -> usize {
    rows.div_ceil(MR) * MR * kp
}

/// `(first column, columns)` tasks over `n`: a multiple of the thread count (none idle while
/// another finishes a last task), each a multiple of [`NR`] wide and its packed slice at most
/// [`SLICE_VALUES`].
fn column_tasks(n: usize, kp: usize, threads: usize) -> Vec<(usize, usize)> {
    let widest = (SLICE_VALUES / kp.max(1)).max(NR);
    let count = n.div_ceil(widest).next_multiple_of(threads);
    let per_task = n.div_ceil(count).next_multiple_of(NR);
    (0..n)
        .step_by(per_task)
        .map(|c0| (c0, per_task.min(n - c0)))
        .collect()
}

/// `a (m, k)` packed for the register tiles: per segment of [`TILE_ROWS`] rows (the row
/// blocks of [`tiles::bf16_tiles`]), blocks of [`MR`] rows, each `[kp/2][MR][2]` — a tile's
/// pairs for one step side by side, and its rows contiguous (rows of a stored matrix lie a
/// power of two apart as often as not, and so many compete for one first-level cache set).
/// Zero past `k` and past the rows (0 × NaN would be NaN, so never a neighbour's value).
/// `m` ≥ 1.
fn pack_rows(m: usize, k: usize, a: Operand<bf16>) -> Vec<bf16> {
    let kp = k.next_multiple_of(2);
    // Full segments, then the last one's blocks only (a decoding step's attention multiplies
    // a few rows: they need a block, not a segment of 516 rows).
    let full = (m - 1) / TILE_ROWS;
    let mut packed =
        vec![bf16::ZERO; full * segment_len(kp) + packed_len(m - full * TILE_ROWS, kp)];
    if kp == 0 {
        return packed;
    }
    packed
        .par_chunks_mut(MR * kp)
        .enumerate()
        .for_each(|(block, dst)| {
            let per_segment = TILE_ROWS.div_ceil(MR);
            let first = (block / per_segment) * TILE_ROWS + (block % per_segment) * MR;
            let segment_end = ((block / per_segment + 1) * TILE_ROWS).min(m);
            for r in 0..MR {
                let i = first + r;
                if i >= segment_end {
                    break; // the rest stays zero
                }
                if !a.transposed && k.is_multiple_of(2) {
                    // Whole pairs at a time: a 32-bit word per pair.
                    let src = &a.data[i * a.ld..][..k];
                    for (q, pair) in src.chunks_exact(2).enumerate() {
                        dst[(q * MR + r) * 2] = pair[0];
                        dst[(q * MR + r) * 2 + 1] = pair[1];
                    }
                } else {
                    for p in 0..k {
                        dst[((p / 2) * MR + r) * 2 + p % 2] = if a.transposed {
                            a.data[p * a.ld + i]
                        } else {
                            a.data[i * a.ld + p]
                        };
                    }
                }
            }
        });
    packed
}

/// Columns `c0..c0 + cols` of `b (k, n)` as panels of [`NR`] columns, each `[kp/2][NR][2]`,
/// zero where a column or the last `k` lies outside `b`.
fn pack_panels(b: Operand<bf16>, c0: usize, cols: usize, k: usize, panels: &mut [bf16]) {
    let kp = k.next_multiple_of(2);
    for (panel, dst) in panels.chunks_mut(NR * kp).enumerate() {
        let first = c0 + panel * NR;
        let width = NR.min(c0 + cols - first);
        if width < NR {
            dst.fill(bf16::ZERO);
        }
        if b.transposed {
            // b's columns are stored rows: column j's values run along k.
            for j in 0..width {
                let col = &b.data[(first + j) * b.ld..][..k];
                for (p, &v) in col.iter().enumerate() {
                    dst[(p / 2) * 2 * NR + 2 * j + p % 2] = v;
                }
            }
        } else {
            for p in 0..k {
                let row = &b.data[p * b.ld + first..][..width];
                let at = (p / 2) * 2 * NR + p % 2;
                for (j, &v) in row.iter().enumerate() {
                    dst[at + 2 * j] = v;
                }
            }
        }
        if k % 2 == 1 {
            let at = (k / 2) * 2 * NR;
            for j in 0..NR {
                dst[at + 2 * j + 1] = bf16::ZERO;
            }
        }
    }
}

/// `tile (rows, cols)` = a packed segment of `rows` rows · `panels`: per block of [`KC`]
/// values of `k`, every panel against every block of [`MR`] rows, the sums added to the tile
/// after the first block of `k`. A panel's block (16 KiB) stays in the first-level cache
/// while the segment's row blocks pass over it.
///
/// # Safety
/// The CPU has AVX-512F and AVX512_BF16; `rows` ≤ [`TILE_ROWS`]; `segment` holds
/// [`packed_len`]`(rows, kp)` packed values; `panels` holds `cols.div_ceil(NR)` panels of `NR × kp`;
/// `tile` holds `rows × cols`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn tile_product(
    segment: &[bf16],
    rows: usize,
    (cols, kp): (usize, usize),
    panels: &[bf16],
    tile: &mut [f32],
) {
    assert!(rows <= TILE_ROWS && segment.len() >= packed_len(rows, kp));
    assert!(tile.len() >= rows * cols && panels.len() >= cols.div_ceil(NR) * NR * kp);
    let cp = tile.as_mut_ptr();
    for k0 in (0..kp).step_by(KC) {
        let kc = KC.min(kp - k0);
        for panel in 0..cols.div_ceil(NR) {
            let width = NR.min(cols - panel * NR);
            let bp = panels.as_ptr().add(panel * NR * kp + k0 * NR);
            for (block, i0) in (0..rows).step_by(MR).enumerate() {
                let t = Block {
                    a: segment.as_ptr().add(block * MR * kp + k0 * MR),
                    b: bp,
                    pairs: kc / 2,
                    c: cp.add(i0 * cols + panel * NR),
                    ldc: cols,
                    width,
                    add: k0 > 0,
                };
                match MR.min(rows - i0) {
                    12 => micro::<12>(t),
                    11 => micro::<11>(t),
                    10 => micro::<10>(t),
                    9 => micro::<9>(t),
                    8 => micro::<8>(t),
                    7 => micro::<7>(t),
                    6 => micro::<6>(t),
                    5 => micro::<5>(t),
                    4 => micro::<4>(t),
                    3 => micro::<3>(t),
                    2 => micro::<2>(t),
                    _ => micro::<1>(t),
                }
            }
        }
    }
}

/// One register tile's operands: `pairs` steps of a packed row block from `a` and of a panel
/// from `b`, the tile's sums at `c` (stride `ldc`), `width` of its [`NR`] columns real.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Block {
    a: *const bf16,
    b: *const bf16,
    pairs: usize,
    c: *mut f32,
    ldc: usize,
    width: usize,
    /// Whether the sums are added to what `c` holds (a later block of `k`).
    add: bool,
}

/// `R` rows × [`NR`] columns: per pair two panel registers, then for each row its pair
/// broadcast and two `vdpbf16ps`.
///
/// # Safety
/// As [`tile_product`], for the block's rows and columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn micro<const R: usize>(t: Block) {
    use std::arch::x86_64::*;
    let lo_mask: __mmask16 = if t.width >= 16 {
        0xffff
    } else {
        ((1u32 << t.width) - 1) as u16
    };
    let hi_mask: __mmask16 = if t.width >= 32 {
        0xffff
    } else if t.width > 16 {
        ((1u32 << (t.width - 16)) - 1) as u16
    } else {
        0
    };
    let mut lo = [_mm512_setzero_ps(); R];
    let mut hi = [_mm512_setzero_ps(); R];
    if t.add {
        for r in 0..R {
            let c = t.c.add(r * t.ldc);
            lo[r] = _mm512_maskz_loadu_ps(lo_mask, c);
            // `wrapping_add`: past a narrow tile's end the mask is empty and nothing is read.
            hi[r] = _mm512_maskz_loadu_ps(hi_mask, c.wrapping_add(16));
        }
    }
    for p in 0..t.pairs {
        let b = t.b.add(p * 2 * NR);
        let b_lo: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.cast()));
        let b_hi: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(NR).cast()));
        for r in 0..R {
            let pair = t.a.add((p * MR + r) * 2).cast::<i32>().read_unaligned();
            let a: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
            lo[r] = _mm512_dpbf16_ps(lo[r], a, b_lo);
            hi[r] = _mm512_dpbf16_ps(hi[r], a, b_hi);
        }
    }
    for r in 0..R {
        let c = t.c.add(r * t.ldc);
        _mm512_mask_storeu_ps(c, lo_mask, lo[r]);
        _mm512_mask_storeu_ps(c.wrapping_add(16), hi_mask, hi[r]);
    }
}

/// Activation rows per pass over a weight row in [`gemv_tile`]: the whole of a decoding batch
/// ([`super::bf16::GEMV_MAX_ROWS`]), so each weight is read from memory once per step.
const GEMV_ROWS: usize = 8;

/// `tile (rows, cols) = x (rows, k) · wᵀ` for `w`'s first `cols` stored rows (stride `ld`) and
/// `x` bf16 rows of `k` (stride `k`): the decoding product, each weight row streamed once
/// against up to [`GEMV_ROWS`] rows, 32 pairs of products per `vdpbf16ps`, a few weight rows
/// per pass so that each block of `x` loaded serves several of them. Every (row, column) sums
/// in its own register in order of `k`, whatever the rows and columns beside it, so a row gets
/// the same bits in any batch. Panics where [`available`] is false.
pub fn gemv_tile(w: &[bf16], ld: usize, cols: usize, k: usize, x: &[bf16], tile: &mut [f32]) {
    assert!(
        available(),
        "vdpbf16ps products asked for on a CPU without them"
    );
    let rows = x.len() / k.max(1);
    assert!(tile.len() >= rows * cols, "tile too small");
    assert!(
        cols == 0 || w.len() >= (cols - 1) * ld + k,
        "weight out of bounds"
    );
    for i0 in (0..rows).step_by(GEMV_ROWS) {
        let block = GEMV_ROWS.min(rows - i0);
        let xs = &x[i0 * k..(i0 + block) * k];
        // Weight rows per pass: one for a single row (measured fastest: 35–40 GB/s of the LM
        // head on AMD Zen 4, against 25–29 with four), else as many as keep weight rows ×
        // activation rows ≤ 16 sums in registers (four rows: 23 GB/s, against 16 with one).
        let per_pass = match block {
            1 => 1,
            2..=4 => 4,
            _ => 2,
        };
        let mut j = 0;
        while j < cols {
            let width = per_pass.min(cols - j);
            let mut sums = [[0f32; GEMV_ROWS]; 4];
            // SAFETY: the CPU has the instructions (asserted); `w` holds rows j..j+width of
            // k values at stride ld (checked above); `xs` holds block × k values.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                dot_block(&w[j * ld..], ld, width, k, xs, block, &mut sums)
            };
            for (c, sums) in sums[..width].iter().enumerate() {
                for (r, &v) in sums[..block].iter().enumerate() {
                    tile[(i0 + r) * cols + j + c] = v;
                }
            }
            j += width;
        }
    }
}

/// `out[c][r] = w[c] · xs[r]` for `width` (≤ 4) weight rows of `w` (stride `ld`) and `rows`
/// rows of `xs` (each `k` long), at most [`GEMV_ROWS`]; width × rows ≤ 16.
///
/// # Safety
/// The CPU has AVX-512F, AVX-512BW and AVX512_BF16; `w` holds `width` rows of `k` at stride
/// `ld`; `xs` holds `rows × k` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn dot_block(
    w: &[bf16],
    ld: usize,
    width: usize,
    k: usize,
    xs: &[bf16],
    rows: usize,
    out: &mut [[f32; GEMV_ROWS]; 4],
) {
    let (w, x) = (w.as_ptr(), xs.as_ptr());
    macro_rules! by_rows {
        ($j:literal) => {
            match rows {
                1 => dot_block_n::<$j, 1>(w, ld, k, x, out),
                2 => dot_block_n::<$j, 2>(w, ld, k, x, out),
                3 => dot_block_n::<$j, 3>(w, ld, k, x, out),
                4 => dot_block_n::<$j, 4>(w, ld, k, x, out),
                5 => dot_block_n::<$j, 5>(w, ld, k, x, out),
                6 => dot_block_n::<$j, 6>(w, ld, k, x, out),
                7 => dot_block_n::<$j, 7>(w, ld, k, x, out),
                _ => dot_block_n::<$j, 8>(w, ld, k, x, out),
            }
        };
    }
    match width {
        4 => by_rows!(4),
        3 => by_rows!(3),
        2 => by_rows!(2),
        _ => by_rows!(1),
    }
}

/// [`dot_block`] for `J` weight rows and `R` activation rows: per block of 32 values, one load
/// of each weight row and of each activation row, `J × R` `vdpbf16ps`; the tail by masked
/// loads (zero past the end in both operands).
///
/// # Safety
/// As [`dot_block`], with `width` = `J` and `rows` = `R`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn dot_block_n<const J: usize, const R: usize>(
    w: *const bf16,
    ld: usize,
    k: usize,
    x: *const bf16,
    out: &mut [[f32; GEMV_ROWS]; 4],
) {
    use std::arch::x86_64::*;
    let (wp, xp) = (w.cast::<i16>(), x.cast::<i16>());
    let mut acc = [[_mm512_setzero_ps(); R]; J];
    let step = |acc: &mut [[__m512; R]; J], at: usize, mask: __mmask32| {
        let mut xv = [_mm512_setzero_ps(); R];
        for (r, xv) in xv.iter_mut().enumerate() {
            *xv = std::mem::transmute::<__m512i, __m512>(_mm512_maskz_loadu_epi16(
                mask,
                xp.add(r * k + at),
            ));
        }
        for (c, acc) in acc.iter_mut().enumerate() {
            let wv: __m512bh =
                std::mem::transmute(_mm512_maskz_loadu_epi16(mask, wp.add(c * ld + at)));
            for (acc, &xv) in acc.iter_mut().zip(&xv) {
                *acc = _mm512_dpbf16_ps(*acc, std::mem::transmute::<__m512, __m512bh>(xv), wv);
            }
        }
    };
    let whole = k / 32 * 32;
    for at in (0..whole).step_by(32) {
        step(&mut acc, at, u32::MAX);
    }
    if whole < k {
        step(&mut acc, whole, (1u32 << (k - whole)) - 1);
    }
    for (c, acc) in acc.iter().enumerate() {
        for (r, &acc) in acc.iter().enumerate() {
            out[c][r] = _mm512_reduce_add_ps(acc);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::vlm::tiles::test_support::{
        assert_bf16_product, bf16_values as values, exact_product,
    };

    fn check(m: usize, n: usize, k: usize, a_t: bool, b_t: bool) {
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        // `a` stored transposed is the same matrix laid out (k, m).
        let a_stored: Vec<bf16> = if a_t {
            (0..k * m).map(|i| a[(i % m) * k + i / m]).collect()
        } else {
            a.clone()
        };
        let a_op = Operand {
            data: &a_stored,
            transposed: a_t,
            ld: if a_t { m } else { k },
        };
        let b_op = Operand {
            data: &b,
            transposed: b_t,
            ld: if b_t { k } else { n },
        };
        let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.01).collect();
        let mut c = vec![bf16::NAN; m * n];
        product((m, n, k), a_op, b_op, Some(&bias), &mut c);
        let what = format!("a_t={a_t} b_t={b_t}");
        assert_bf16_product((m, n, k), (&a, &b, b_t), &bias, &c, &what);
    }

    #[test]
    fn products_match_exact_sums_in_every_layout_and_edge() {
        if !available() {
            return; // no vdpbf16ps on this CPU: the plan never chooses these kernels
        }
        // Tails of every kind: rows not a multiple of MR, columns not of NR, k odd, k past
        // one cache block (KC), a second segment of TILE_ROWS cut short, one row, one column,
        // and no k, no rows, no columns.
        for (m, n, k) in [
            (13, 33, 17),
            (12, 32, 256),
            (25, 70, 513),
            (1, 1, 1),
            (40, 5, 600),
            (600, 100, 64),
            (7, 1000, 3),
            (30, 40, 0),
            (0, 5, 7),
            (5, 0, 7),
        ] {
            for (a_t, b_t) in [(false, true), (false, false), (true, true), (true, false)] {
                check(m, n, k, a_t, b_t);
            }
        }
    }

    #[test]
    fn panels_interleave_pairs_and_pad_with_zeros() {
        // b (k = 3, n = 2) row-major: [[1, 2], [3, 4], [5, 6]].
        let b: Vec<bf16> = (1..=6).map(|v| bf16::from_f32(v as f32)).collect();
        let op = Operand {
            data: &b,
            transposed: false,
            ld: 2,
        };
        let mut panels = vec![bf16::NAN; NR * 4];
        pack_panels(op, 0, 2, 3, &mut panels);
        let v = |i: usize| panels[i].to_f32();
        // Pair 0: column 0 (1, 3), column 1 (2, 4); pair 1: (5, 0), (6, 0); the rest zero.
        assert_eq!([v(0), v(1), v(2), v(3)], [1.0, 3.0, 2.0, 4.0]);
        assert_eq!(
            [v(2 * NR), v(2 * NR + 1), v(2 * NR + 2), v(2 * NR + 3)],
            [5.0, 0.0, 6.0, 0.0]
        );
        assert!(panels
            .iter()
            .enumerate()
            .filter(|(i, _)| !matches!(i % (2 * NR), 0..=3))
            .all(|(_, v)| v.to_f32() == 0.0));
    }

    #[test]
    fn decoding_rows_match_exact_sums_and_keep_their_bits_in_any_batch() {
        if !available() {
            return;
        }
        for k in [1, 31, 32, 33, 64, 100, 2048 + 17] {
            let n = 37;
            let w = values(n * k, 5);
            let x = values(GEMV_ROWS * k, 6);
            let mut all = vec![f32::NAN; GEMV_ROWS * n];
            gemv_tile(&w, k, n, k, &x, &mut all);
            let want = exact_product((GEMV_ROWS, n, k), &x, &w, true);
            for (g, e) in all.iter().zip(&want) {
                assert!((*g as f64 - e).abs() < 1e-3, "k={k}: {g} vs {e}");
            }
            for rows in 1..GEMV_ROWS {
                let mut some = vec![f32::NAN; rows * n];
                gemv_tile(&w, k, n, k, &x[(GEMV_ROWS - rows) * k..], &mut some);
                assert_eq!(some, all[(GEMV_ROWS - rows) * n..], "k={k}, {rows} rows");
            }
        }
    }
}
