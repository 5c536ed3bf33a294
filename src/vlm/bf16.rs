//! bf16 matrix products on the CPU: which kernels make them, and the project's own.
//!
//! A bf16 product here is what PyTorch's is: bf16 operands, f32 accumulation, one rounding of
//! the result to bf16 (a bias added in f32 before it). The product of two bf16 values is exact
//! in f32, so kernels that widen the operands to f32 and multiply-add in f32 compute the same
//! sums as native bf16 instructions; only the summation order differs.
//!
//! Two kinds of products, two choices, made once per process ([`plan`]):
//! - **Decoding** (a few activation rows against every weight, memory-bound): our own
//!   matrix-vector kernels stream each bf16 weight once — by `vdpbf16ps` on CPUs with
//!   AVX512_BF16 ([`super::dpbf16::gemv_tile`]: 26 GB/s of the LM head at four rows on AMD
//!   Zen 4, against 11 GB/s widening), else widening it in registers ([`gemv_tile`], AVX2+FMA).
//!   Only on CPUs with AMX tiles are the decoder's weights instead packed for MKL's packed
//!   bf16 GEMM ([`super::packed`], measured at 16–19 GB/s on Sapphire Rapids); without AMX
//!   MKL's packed products with one row ran at about 1 GB/s of weights (AMD Zen 4).
//! - **Prompts** (thousands of rows, compute-bound): on CPUs with AMX, MKL's native bf16 GEMM
//!   (measured at PyTorch's speed on Sapphire Rapids); on CPUs with AVX512_BF16 but no AMX
//!   (AMD Zen 4), our `vdpbf16ps` GEMM ([`super::dpbf16`]: 0.75–1.03× PyTorch's bf16 GEMM
//!   throughput on two Zen 4 cores, about 2× MKL's native bf16 GEMM there); elsewhere the weight's column slices are
//!   widened to f32 in cache-sized tiles and multiplied by an f32 GEMM (MKL's when it loads,
//!   else the `gemm` crate's), so a CPU without bf16 instructions computes a prompt at its
//!   f32 speed while keeping bf16 weights (half the memory, half the bytes per decoding step).
//!
//! `LKALERT_BF16_KERNELS` overrides the choice: `own` (our kernels for every bf16 product;
//! MKL, if loaded, only for the f32 GEMM of widened tiles), `mkl` (MKL's native and packed bf16
//! GEMMs wherever the CPU has bf16 instructions, as before this module existed), or `auto`.

use std::sync::OnceLock;

use half::bf16;
use rayon::prelude::*;

use super::kernels;
use super::mkl;

use super::tiles::{self, Operand};

/// Up to this many rows a bf16 product against a stored-transposed right-hand side (a weight
/// `(n, k)`, or the keys of the cache) takes the matrix-vector kernel: the same bound as f32's
/// ([`super::linear::GEMV_MAX_ROWS`]), so a prompt decoded in a batch of up to this many rows
/// gets the bits it gets alone.
pub const GEMV_MAX_ROWS: usize = super::linear::GEMV_MAX_ROWS;

/// Widened right-hand-side values per prompt task: 2^20 f32 (4 MiB) keeps a task's slice in
/// the last-level cache while its rows are multiplied.
const WIDE_SLICE_VALUES: usize = 1 << 20;

/// The kernels a prompt-sized bf16 product goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PromptKernel {
    /// MKL's native bf16 GEMM (AVX512_BF16 or AMX).
    MklNative,
    /// Our `vdpbf16ps` GEMM (AVX512_BF16).
    Dpbf16,
    /// Operands widened to f32 in tiles, multiplied by an f32 GEMM.
    Widened,
}

/// The kernels a decoding step's few rows go to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeKernel {
    /// The decoder's large weights packed at load for MKL's packed bf16 GEMM (AMX); the other
    /// decoding products by [`super::dpbf16::gemv_tile`].
    MklPacked,
    /// Our `vdpbf16ps` matrix-vector kernel ([`super::dpbf16::gemv_tile`], AVX512_BF16).
    Dpbf16,
    /// Our matrix-vector kernel widening the weights in registers ([`gemv_tile`], AVX2+FMA).
    Widening,
}

/// How this process computes bf16 products on the CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    pub prompt: PromptKernel,
    pub decode: DecodeKernel,
}

impl Plan {
    /// One line for `/v1/model` and the log.
    pub fn describe(&self) -> String {
        let prompt =
            match self.prompt {
                PromptKernel::MklNative => "prompts by MKL's native bf16 GEMM".to_string(),
                PromptKernel::Dpbf16 => "prompts by lkalert's AVX512_BF16 GEMM".to_string(),
                PromptKernel::Widened => {
                    format!(
                "prompts by {} f32 GEMM on weights widened in tiles (no native bf16 products \
                 chosen here)",
                if mkl::get().is_ok() { "MKL's" } else { "the gemm crate's" }
            )
                }
            };
        let decode = match self.decode {
            DecodeKernel::MklPacked => {
                "decoding on weights packed for MKL (AMX), the other decoding products by \
                 lkalert's AVX512_BF16 matrix-vector kernel"
            }
            DecodeKernel::Dpbf16 => "decoding by lkalert's AVX512_BF16 matrix-vector kernel",
            DecodeKernel::Widening => "decoding by lkalert's bf16 matrix-vector kernel",
        };
        format!("bf16 weights; {prompt}; {decode}")
    }

    /// Whether the decoder's large weights are packed for MKL's packed GEMM at load; when not,
    /// decoding rows go to our matrix-vector kernels.
    pub fn packs_weights(&self) -> bool {
        self.decode == DecodeKernel::MklPacked
    }
}

/// Whether this CPU has AMX tiles for bf16 (CPUID leaf 7, EDX bit 22).
pub fn cpu_has_amx_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // CPUID leaf 7 exists on every x86-64 CPU that runs this (AVX2-era and later); on an
        // older one the bit reads as 0.
        let leaf = std::arch::x86_64::__cpuid_count(7, 0);
        leaf.edx & (1 << 22) != 0
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The choice for this process (see the module doc), or why bf16 cannot be computed here.
pub fn plan() -> Result<Plan, &'static str> {
    static PLAN: OnceLock<Result<Plan, String>> = OnceLock::new();
    PLAN.get_or_init(|| {
        let choice = std::env::var("LKALERT_BF16_KERNELS").unwrap_or_default();
        decide(
            choice.as_str(),
            Cpu {
                mkl_native: mkl::bf16().is_ok(),
                amx: cpu_has_amx_bf16(),
                dpbf16: super::dpbf16::available(),
                own_fast: kernels::fast(),
            },
        )
    })
    .as_ref()
    .map(|p| *p)
    .map_err(|e| e.as_str())
}

/// What [`plan`] chooses from.
#[derive(Debug, Clone, Copy)]
struct Cpu {
    /// MKL's native bf16 GEMM is usable here (MKL loads, the CPU has bf16 instructions).
    mkl_native: bool,
    /// The CPU has AMX tiles.
    amx: bool,
    /// The CPU runs `vdpbf16ps` (AVX512_BF16).
    dpbf16: bool,
    /// Our matrix-vector kernel runs at full speed (AVX2+FMA).
    own_fast: bool,
}

/// [`plan`] from the override and the CPU.
fn decide(choice: &str, cpu: Cpu) -> Result<Plan, String> {
    let own = if cpu.dpbf16 {
        Plan {
            prompt: PromptKernel::Dpbf16,
            decode: DecodeKernel::Dpbf16,
        }
    } else {
        Plan {
            prompt: PromptKernel::Widened,
            decode: DecodeKernel::Widening,
        }
    };
    let native_plan = |packs: bool| Plan {
        prompt: PromptKernel::MklNative,
        decode: if packs {
            DecodeKernel::MklPacked
        } else {
            DecodeKernel::Widening
        },
    };
    match choice {
        "" | "auto" => Ok(if cpu.amx && cpu.mkl_native {
            native_plan(true)
        } else if cpu.dpbf16 || cpu.own_fast {
            own
        } else if cpu.mkl_native {
            native_plan(false)
        } else {
            return Err(
                "neither bf16 instructions with MKL nor AVX2+FMA for lkalert's own \
                        bf16 kernels"
                    .into(),
            );
        }),
        "own" if cpu.dpbf16 || cpu.own_fast => Ok(own),
        "own" => Err(
            "LKALERT_BF16_KERNELS=own, but this CPU has neither AVX512_BF16 nor \
                      AVX2+FMA for lkalert's bf16 kernels"
                .into(),
        ),
        "mkl" if cpu.mkl_native => Ok(native_plan(true)),
        "mkl" => Err(
            "LKALERT_BF16_KERNELS=mkl, but MKL's native bf16 GEMM is not usable here \
                      (no AVX512_BF16, or MKL not loaded)"
                .into(),
        ),
        other => Err(format!(
            "LKALERT_BF16_KERNELS is `{other}`; expected auto, own or mkl"
        )),
    }
}

/// `out (m, n) = a (m, k) · b (k, n) + bias`, accumulated in f32 and rounded once to bf16, by
/// the kernels of [`plan`]; `out` is row-major with `n` columns. Panics where [`plan`] fails
/// (callers check [`super::products::handles_bf16`] first).
pub fn product(
    (m, n, k): (usize, usize, usize),
    a: Operand<bf16>,
    b: Operand<bf16>,
    bias: Option<&[f32]>,
    out: &mut [bf16],
) {
    let plan = plan().expect("bf16 products asked for where none can be made");
    if m <= GEMV_MAX_ROWS && b.transposed {
        return gemv((m, n, k), a, b, bias, out);
    }
    product_by(plan.prompt, (m, n, k), a, b, bias, out)
}

/// [`product`] by the prompt kernel given, whatever the plan (for benchmarks); panics where
/// that kernel cannot run here.
pub fn product_by(
    kernel: PromptKernel,
    (m, n, k): (usize, usize, usize),
    a: Operand<bf16>,
    b: Operand<bf16>,
    bias: Option<&[f32]>,
    out: &mut [bf16],
) {
    match kernel {
        PromptKernel::MklNative => mkl::bf16()
            .expect("MKL's native bf16 GEMM is not usable here")
            .gemm_bf16((m, n, k), a, b, bias, out),
        PromptKernel::Dpbf16 => super::dpbf16::product((m, n, k), a, b, bias, out),
        PromptKernel::Widened => widened((m, n, k), a, b, bias, out),
    }
}

/// `a` as f32 rows (m, k), however it is stored.
fn widen_rows(m: usize, k: usize, a: Operand<bf16>) -> Vec<f32> {
    let mut wide = vec![0f32; m * k];
    let widen_row = |(i, row): (usize, &mut [f32])| {
        if a.transposed {
            for (p, v) in row.iter_mut().enumerate() {
                *v = widen(a.data[p * a.ld + i]);
            }
        } else {
            widen_into(&a.data[i * a.ld..][..k], row);
        }
    };
    // A decoding step's few rows are widened on this thread (a parallel split would cost more
    // than the copy, hundreds of times a step); a prompt's over the pool.
    if m <= GEMV_MAX_ROWS {
        wide.chunks_mut(k.max(1)).enumerate().for_each(widen_row);
    } else {
        wide.par_chunks_mut(k.max(1))
            .enumerate()
            .for_each(widen_row);
    }
    wide
}

/// A bf16 value as f32: its bits in the upper half (exact).
#[inline(always)]
fn widen(v: bf16) -> f32 {
    f32::from_bits((v.to_bits() as u32) << 16)
}

/// `dst[i] = src[i]` widened; a loop the compiler vectorises.
#[inline(always)]
fn widen_into(src: &[bf16], dst: &mut [f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = widen(s);
    }
}

/// Columns per decoding task: as the f32 matrix-vector path (balance over the threads).
const GEMV_COLS_PER_TASK: usize = 256;

/// The matrix-vector path: each column of `b` (a row of the stored `bᵀ`) streamed once against
/// the few rows of `a`, widened to f32 once.
fn gemv(
    (m, n, k): (usize, usize, usize),
    a: Operand<bf16>,
    b: Operand<bf16>,
    bias: Option<&[f32]>,
    out: &mut [bf16],
) {
    assert!(
        b.transposed,
        "the matrix-vector path reads columns of b as rows"
    );
    let tasks = column_tasks(n, GEMV_COLS_PER_TASK);
    // vdpbf16ps wherever the plan does not ask for widening: with weights packed for MKL
    // (AMX) too, for the products that are not (the attention's, the narrow weights').
    if plan().is_ok_and(|p| p.decode != DecodeKernel::Widening) && super::dpbf16::available() {
        // bf16 rows as they are (copied only when stored otherwise than as k-long rows).
        let x: std::borrow::Cow<[bf16]> = if !a.transposed && a.ld == k {
            std::borrow::Cow::Borrowed(&a.data[..m * k])
        } else {
            std::borrow::Cow::Owned(
                (0..m * k)
                    .map(|i| {
                        let (r, p) = (i / k, i % k);
                        if a.transposed {
                            a.data[p * a.ld + r]
                        } else {
                            a.data[r * a.ld + p]
                        }
                    })
                    .collect(),
            )
        };
        return tiles::bf16_tiles((m, n, k), &tasks, bias, out, |task, r0, rows, tile| {
            let (c0, cols) = tasks[task];
            super::dpbf16::gemv_tile(
                &b.data[c0 * b.ld..],
                b.ld,
                cols,
                k,
                &x[r0 * k..][..rows * k],
                tile,
            );
        });
    }
    let x = widen_rows(m, k, a);
    tiles::bf16_tiles((m, n, k), &tasks, bias, out, |task, r0, rows, tile| {
        let (c0, cols) = tasks[task];
        gemv_tile(
            &b.data[c0 * b.ld..],
            b.ld,
            cols,
            k,
            &x[r0 * k..][..rows * k],
            tile,
        );
    });
}

/// `tile (rows, cols) = x (rows, k) · wᵀ` for `w`'s first `cols` stored rows (stride `ld`),
/// each weight row read once from memory and widened once per chunk, then multiplied into up
/// to [`ROW_BLOCK`] activation rows at a time. Row `i` of the result depends only on row `i` of
/// `x`: every row sums in the same order whatever the rows beside it, and on every CPU.
pub fn gemv_tile(w: &[bf16], ld: usize, cols: usize, k: usize, x: &[f32], tile: &mut [f32]) {
    let rows = x.len() / k.max(1);
    assert!(tile.len() >= rows * cols, "tile too small");
    assert!(
        cols == 0 || w.len() >= (cols - 1) * ld + k,
        "weight out of bounds"
    );
    let mut sums = [0f32; ROW_BLOCK];
    for j in 0..cols {
        let w_row = &w[j * ld..][..k];
        for i in (0..rows).step_by(ROW_BLOCK) {
            let block = ROW_BLOCK.min(rows - i);
            dot_rows(w_row, &x[i * k..(i + block) * k], &mut sums[..block]);
            for (r, &v) in sums[..block].iter().enumerate() {
                tile[(i + r) * cols + j] = v;
            }
        }
    }
}

/// Activation rows multiplied per pass over a weight row: four rows of [`LANES`] sums take
/// eight of AVX2's sixteen registers, leaving room for the widened weights.
const ROW_BLOCK: usize = 4;

/// Lanes of each row's partial sums: two AVX2 registers per row. With two FMA pipes and four
/// cycles' latency, four rows keep the pipes full, and one row still multiplies faster than
/// memory delivers the weights.
const LANES: usize = 16;

/// Partial sums of up to [`ROW_BLOCK`] rows.
type Sums = [[f32; LANES]; ROW_BLOCK];

/// `out[r]` = `w · xs[r]` for the `out.len()` rows of `xs` (at most [`ROW_BLOCK`]): each chunk
/// of [`LANES`] weights multiply-added into every row's `LANES` strided sums (the AVX2 kernel
/// where the CPU has it; the same arithmetic lane by lane elsewhere), then the sums combined
/// pairwise and the tail added, as [`kernels::dot`] does.
fn dot_rows(w: &[bf16], xs: &[f32], out: &mut [f32]) {
    let (k, rows) = (w.len(), out.len());
    assert!(
        rows <= ROW_BLOCK && xs.len() == rows * k,
        "rows of the wrong size"
    );
    let chunks = k / LANES;
    let mut acc: Sums = [[0f32; LANES]; ROW_BLOCK];
    #[cfg(target_arch = "x86_64")]
    if kernels::fast() {
        // SAFETY: the CPU has AVX2 and FMA (checked); `xs` holds rows × k values (checked).
        unsafe { chunks_avx2(w, xs, rows, chunks, &mut acc) };
    } else {
        chunks_portable(w, xs, rows, chunks, &mut acc);
    }
    #[cfg(not(target_arch = "x86_64"))]
    chunks_portable(w, xs, rows, chunks, &mut acc);
    for (r, (acc, out)) in acc.iter_mut().zip(out.iter_mut()).enumerate() {
        let mut sum = kernels::combine_pairwise(acc);
        for i in chunks * LANES..k {
            sum = widen(w[i]).mul_add(xs[r * k + i], sum);
        }
        *out = sum;
    }
}

/// The chunks of [`dot_rows`], lane by lane.
fn chunks_portable(w: &[bf16], xs: &[f32], rows: usize, chunks: usize, acc: &mut Sums) {
    let k = w.len();
    for c in 0..chunks {
        for l in 0..LANES {
            let wv = widen(w[c * LANES + l]);
            for (r, acc) in acc[..rows].iter_mut().enumerate() {
                acc[l] = wv.mul_add(xs[r * k + c * LANES + l], acc[l]);
            }
        }
    }
}

/// The chunks of [`dot_rows`] in AVX2: per chunk two widening loads (`vpmovzxwd` + shift), then
/// two fused multiply-adds per row, all sums in registers.
///
/// # Safety
/// The CPU has AVX2 and FMA; `xs` holds `rows × w.len()` values, `rows` ≤ [`ROW_BLOCK`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chunks_avx2(w: &[bf16], xs: &[f32], rows: usize, chunks: usize, acc: &mut Sums) {
    match rows {
        4 => chunks_avx2_rows::<4>(w, xs, chunks, acc),
        3 => chunks_avx2_rows::<3>(w, xs, chunks, acc),
        2 => chunks_avx2_rows::<2>(w, xs, chunks, acc),
        _ => chunks_avx2_rows::<1>(w, xs, chunks, acc),
    }
}

/// [`chunks_avx2`] for `R` rows.
///
/// # Safety
/// As [`chunks_avx2`], with `rows` = `R`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chunks_avx2_rows<const R: usize>(w: &[bf16], xs: &[f32], chunks: usize, acc: &mut Sums) {
    use std::arch::x86_64::*;
    let k = w.len();
    let wp = w.as_ptr().cast::<u16>();
    let mut lo = [_mm256_setzero_ps(); R];
    let mut hi = [_mm256_setzero_ps(); R];
    for c in 0..chunks {
        let p = wp.add(c * LANES);
        // bf16 → f32 is the 16 bits moved to the top half: exact.
        let wl = _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(
            _mm_loadu_si128(p.cast()),
        )));
        let wh = _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(
            _mm_loadu_si128(p.add(8).cast()),
        )));
        for r in 0..R {
            let xp = xs.as_ptr().add(r * k + c * LANES);
            lo[r] = _mm256_fmadd_ps(wl, _mm256_loadu_ps(xp), lo[r]);
            hi[r] = _mm256_fmadd_ps(wh, _mm256_loadu_ps(xp.add(8)), hi[r]);
        }
    }
    for r in 0..R {
        _mm256_storeu_ps(acc[r].as_mut_ptr(), lo[r]);
        _mm256_storeu_ps(acc[r].as_mut_ptr().add(8), hi[r]);
    }
}

/// A dot product of bf16 weights with f32 values, in the order of the matrix-vector kernel.
pub fn dot(w: &[bf16], x: &[f32]) -> f32 {
    let k = w.len().min(x.len());
    let mut out = [0f32; 1];
    gemv_tile(&w[..k], k, 1, k, &x[..k], &mut out);
    out[0]
}

/// `(first column, columns)` tasks of at most `per_task` columns over `n`.
fn column_tasks(n: usize, per_task: usize) -> Vec<(usize, usize)> {
    let per_task = per_task.max(1);
    (0..n)
        .step_by(per_task)
        .map(|c0| (c0, per_task.min(n - c0)))
        .collect()
}

thread_local! {
    /// Each thread's widened slice of the right-hand side, kept between calls.
    static WIDE_B: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The prompt path without bf16 instructions: `a` widened once, each task's column slice of
/// `b` widened into its thread's cache-sized buffer, multiplied by an f32 GEMM per row block.
fn widened(
    (m, n, k): (usize, usize, usize),
    a: Operand<bf16>,
    b: Operand<bf16>,
    bias: Option<&[f32]>,
    out: &mut [bf16],
) {
    let wide_a = widen_rows(m, k, a);
    // Enough tasks to balance the threads, none wider than a cache-sized slice.
    let threads = rayon::current_num_threads().max(1);
    let by_cache = (WIDE_SLICE_VALUES / k.max(1)).max(16);
    let per_task = n
        .div_ceil(threads)
        .min(by_cache)
        .next_multiple_of(16)
        .max(16);
    let tasks = column_tasks(n, per_task);
    tiles::bf16_tiles((m, n, k), &tasks, bias, out, |task, r0, rows, tile| {
        let (c0, cols) = tasks[task];
        WIDE_B.with_borrow_mut(|wide_b| {
            // The slice as `cols` rows of k (bᵀ's rows), whatever b's layout, widened once per
            // task: its later row blocks run right after on this thread (`bf16_tiles`).
            if wide_b.len() < cols * k {
                wide_b.resize(cols * k, 0.0);
            }
            let wide_b = &mut wide_b[..cols * k];
            if r0 == 0 {
                if b.transposed {
                    for (j, row) in wide_b.chunks_mut(k).enumerate() {
                        widen_into(&b.data[(c0 + j) * b.ld..][..k], row);
                    }
                } else {
                    for p in 0..k {
                        let src = &b.data[p * b.ld + c0..][..cols];
                        for (j, &v) in src.iter().enumerate() {
                            wide_b[j * k + p] = widen(v);
                        }
                    }
                }
            }
            f32_product(rows, cols, k, &wide_a[r0 * k..][..rows * k], wide_b, tile);
        })
    });
}

/// `tile (m, n) = a (m, k) · btᵀ` in f32 on this thread, for row-major `a` and `bt (n, k)`:
/// MKL's GEMM where it loads, else the `gemm` crate's.
fn f32_product(m: usize, n: usize, k: usize, a: &[f32], bt: &[f32], tile: &mut [f32]) {
    if let Ok(mkl) = mkl::get() {
        return mkl.sgemm_tile((m, n, k), a, bt, tile);
    }
    gemm_crate_product(m, n, k, a, bt, tile)
}

/// [`f32_product`] by the `gemm` crate (where MKL does not load), on this thread.
fn gemm_crate_product(m: usize, n: usize, k: usize, a: &[f32], bt: &[f32], tile: &mut [f32]) {
    assert!(a.len() >= m * k && bt.len() >= n * k && tile.len() >= m * n);
    // SAFETY: `tile` holds m × n (row stride n), `a` m × k (row stride k), `bt` n × k read
    // as the k × n right-hand side (column stride k); all checked above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            tile.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            bt.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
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

    use crate::vlm::tiles::test_support::{
        assert_bf16_product, bf16_values as values, exact_product,
    };

    fn check(
        m: usize,
        n: usize,
        k: usize,
        b_t: bool,
        run: impl Fn(Operand<bf16>, Operand<bf16>, &[f32], &mut [bf16]),
    ) {
        let a = values(m * k, 1);
        let b = values(k * n, 2);
        let a_op = Operand {
            data: &a,
            transposed: false,
            ld: k,
        };
        let b_op = Operand {
            data: &b,
            transposed: b_t,
            ld: if b_t { k } else { n },
        };
        let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.01).collect();
        let mut c = vec![bf16::NAN; m * n];
        run(a_op, b_op, &bias, &mut c);
        assert_bf16_product((m, n, k), (&a, &b, b_t), &bias, &c, &format!("b_t={b_t}"));
    }

    const SHAPES: [(usize, usize, usize); 7] = [
        (1, 700, 96),
        (3, 300, 130),
        (8, 257, 65),
        (150, 40, 64),
        (257, 3, 17),
        (600, 70, 24),
        (40, 1000, 0),
    ];

    #[test]
    fn widened_products_match_exact_sums_in_every_layout() {
        for (m, n, k) in SHAPES {
            for b_t in [true, false] {
                check(m, n, k, b_t, |a, b, bias, out| {
                    widened((m, n, k), a, b, Some(bias), out)
                });
            }
        }
    }

    #[test]
    fn widened_products_on_the_gemm_crate_match_too() {
        // Without MKL's f32 GEMM (the path of an image without MKL): the gemm crate's.
        for (m, n, k) in [(150, 40, 64), (9, 33, 300)] {
            let a = values(m * k, 3);
            let b = values(n * k, 4);
            let wa: Vec<f32> = a.iter().map(|&v| widen(v)).collect();
            let wb: Vec<f32> = b.iter().map(|&v| widen(v)).collect();
            let mut tile = vec![f32::NAN; m * n];
            gemm_crate_product(m, n, k, &wa, &wb, &mut tile);
            let want = exact_product((m, n, k), &a, &b, true);
            for (g, w) in tile.iter().zip(&want) {
                assert!((*g as f64 - w).abs() < 1e-3, "{g} vs {w}");
            }
        }
    }

    #[test]
    fn decoding_rows_match_exact_sums() {
        for (m, n, k) in SHAPES.into_iter().filter(|s| s.0 <= GEMV_MAX_ROWS) {
            check(m, n, k, true, |a, b, bias, out| {
                gemv((m, n, k), a, b, Some(bias), out)
            });
        }
    }

    #[test]
    fn a_decoding_row_gets_the_same_bits_in_any_batch() {
        let (n, k) = (300, 2048 + 17);
        let w = values(n * k, 5);
        let x: Vec<f32> = values(GEMV_MAX_ROWS * k, 6)
            .iter()
            .map(|&v| widen(v))
            .collect();
        let mut alone = vec![0f32; n];
        gemv_tile(&w, k, n, k, &x[2 * k..3 * k], &mut alone);
        let mut all = vec![0f32; GEMV_MAX_ROWS * n];
        gemv_tile(&w, k, n, k, &x, &mut all);
        assert_eq!(alone, all[2 * n..3 * n]);
    }

    #[test]
    fn the_avx2_kernel_and_the_lane_by_lane_one_give_the_same_bits() {
        if !kernels::fast() {
            return; // only the lane-by-lane kernel runs here
        }
        let k = 16 * 9 + 5;
        let w = values(k, 8);
        let xs: Vec<f32> = values(ROW_BLOCK * k, 9).iter().map(|&v| widen(v)).collect();
        for rows in 1..=ROW_BLOCK {
            let (mut simd, mut plain): (Sums, Sums) = Default::default();
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AVX2 and FMA are there (checked above); xs holds rows × k values.
            unsafe {
                chunks_avx2(&w, &xs[..rows * k], rows, k / LANES, &mut simd)
            };
            chunks_portable(&w, &xs[..rows * k], rows, k / LANES, &mut plain);
            assert_eq!(simd, plain, "{rows} rows");
        }
    }

    #[test]
    fn dot_matches_a_plain_sum_at_every_length() {
        for k in [0, 1, 63, 64, 65, 200, 1000] {
            let w = values(k, 7);
            let x: Vec<f32> = (0..k).map(|i| (i % 5) as f32 * 0.5).collect();
            let plain: f64 = w.iter().zip(&x).map(|(a, b)| a.to_f64() * *b as f64).sum();
            assert!((dot(&w, &x) as f64 - plain).abs() < 1e-3, "k={k}");
        }
    }

    #[test]
    fn the_plan_follows_the_cpu_and_the_override() {
        let cpu = |mkl_native, amx, dpbf16| Cpu {
            mkl_native,
            amx,
            dpbf16,
            own_fast: true,
        };
        let plan = |prompt, decode| Plan { prompt, decode };
        let (widened, dp, mkl) = (
            plan(PromptKernel::Widened, DecodeKernel::Widening),
            plan(PromptKernel::Dpbf16, DecodeKernel::Dpbf16),
            plan(PromptKernel::MklNative, DecodeKernel::MklPacked),
        );
        // No bf16 instructions (AVX2 machines, AMD Zen 3): our widened tiles and GEMV.
        assert_eq!(decide("", cpu(false, false, false)), Ok(widened));
        // AVX512_BF16 without AMX (AMD Zen 4): our vdpbf16ps GEMM and GEMV, with or without MKL.
        for mkl_native in [true, false] {
            assert_eq!(decide("auto", cpu(mkl_native, false, true)), Ok(dp));
        }
        // AMX (Sapphire Rapids) with MKL: MKL for both, weights packed; without MKL our own.
        assert_eq!(decide("", cpu(true, true, true)), Ok(mkl));
        assert_eq!(decide("", cpu(false, true, true)), Ok(dp));
        assert_eq!(decide("own", cpu(true, true, true)), Ok(dp));
        assert_eq!(decide("mkl", cpu(true, false, true)), Ok(mkl));
        assert!(decide("mkl", cpu(false, false, true)).is_err());
        assert!(decide("fast", cpu(true, true, true))
            .unwrap_err()
            .contains("fast"));
        let slow = Cpu {
            own_fast: false,
            ..cpu(false, false, false)
        };
        assert!(decide("", slow).is_err());
        assert!(decide("own", slow).is_err());
    }
}
