//! Native bf16 matrix products on the CPU: Intel MKL's `cblas_gemm_bf16bf16f32`, loaded at run
//! time.
//!
//! candle's CPU backend widens bf16 operands to f32 inside every product, which makes a bf16
//! decoder many times slower than f32. MKL multiplies bf16 directly (AVX512_BF16 or AMX tiles,
//! f32 accumulation, as PyTorch's oneDNN does), so on a CPU with bf16 instructions a bf16 pack
//! computes in bf16 when MKL can be loaded. MKL is not linked: it is found at run time — the
//! library named by `LKALERT_MKL`, else `libmkl_rt.so.3` / `.so.2` / `.so` on the loader's path
//! (the PyPI `mkl` wheel, Debian's `libmkl-rt`; `tools/fetch-mkl.sh` fetches one). Without it, or
//! without bf16 instructions, bf16 packs compute in f32 as before ([`super::dtype`]).
//!
//! MKL runs single-threaded here (its sequential layer, which needs no OpenMP runtime); the
//! products are split over the caller's rayon threads, so a worker's thread budget holds.

use std::sync::OnceLock;

use candle_core::{DType, Device, Storage, Tensor, D};
use half::bf16;
use rayon::prelude::*;

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;
const MKL_THREADING_SEQUENTIAL: i32 = 1;

/// Columns of the output per parallel task when the output has few rows (decoding: a few rows
/// against a large weight): small enough to balance the threads.
const COLS_PER_SMALL_TASK: usize = 256;
/// Up to this many rows an output counts as few.
const FEW_ROWS: usize = 16;

type GemmBf16 = unsafe extern "C" fn(
    layout: i32,
    trans_a: i32,
    trans_b: i32,
    m: i32,
    n: i32,
    k: i32,
    alpha: f32,
    a: *const u16,
    lda: i32,
    b: *const u16,
    ldb: i32,
    beta: f32,
    c: *mut f32,
    ldc: i32,
);

/// MKL's bf16 GEMM, loaded.
pub struct Bf16Gemm {
    gemm: GemmBf16,
    /// Where it was loaded from, for the log.
    pub source: String,
    _lib: libloading::Library,
}

/// A matrix operand in memory: row-major, or the transpose of a row-major matrix.
#[derive(Debug, Clone, Copy)]
pub struct Operand<'a> {
    pub data: &'a [bf16],
    /// Whether the matrix is stored transposed (its columns are contiguous).
    pub transposed: bool,
    /// Distance between consecutive stored rows.
    pub ld: usize,
}

/// The loaded library, or why there is none (the first call decides).
pub fn get() -> Result<&'static Bf16Gemm, &'static str> {
    static LOADED: OnceLock<Result<Bf16Gemm, String>> = OnceLock::new();
    LOADED.get_or_init(load).as_ref().map_err(|e| e.as_str())
}

/// Whether the CPU has bf16 dot-product instructions (AVX512_BF16; AMX-BF16 machines have it
/// too). Without them MKL would widen to f32 itself, and our f32 kernels are as good.
pub fn cpu_has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn load() -> Result<Bf16Gemm, String> {
    if !cpu_has_bf16() {
        return Err("the CPU has no bf16 instructions (AVX512_BF16)".into());
    }
    let candidates: Vec<String> = match std::env::var("LKALERT_MKL") {
        Ok(path) if !path.is_empty() => vec![path],
        _ => ["libmkl_rt.so.3", "libmkl_rt.so.2", "libmkl_rt.so"]
            .map(String::from)
            .to_vec(),
    };
    let mut errors = Vec::new();
    for name in &candidates {
        // SAFETY: loading MKL runs its initialisers, which have no preconditions.
        match unsafe { libloading::Library::new(name) } {
            Ok(lib) => return bind(lib, name),
            Err(e) => errors.push(format!("{name}: {e}")),
        }
    }
    Err(format!(
        "MKL not found (set LKALERT_MKL to libmkl_rt.so): {}",
        errors.join("; ")
    ))
}

fn bind(lib: libloading::Library, name: &str) -> Result<Bf16Gemm, String> {
    // SAFETY: the symbols have these C signatures in every MKL that exports them (mkl_cblas.h,
    // mkl_service.h; LP64 interface, the default of the runtime library).
    unsafe {
        let set_layer = lib
            .get::<unsafe extern "C" fn(i32) -> i32>(b"MKL_Set_Threading_Layer\0")
            .map_err(|e| format!("{name}: {e}"))?;
        set_layer(MKL_THREADING_SEQUENTIAL);
        let gemm = *lib
            .get::<GemmBf16>(b"cblas_gemm_bf16bf16f32\0")
            .map_err(|e| format!("{name} has no bf16 GEMM (MKL 2020 or later needed): {e}"))?;
        Ok(Bf16Gemm {
            gemm,
            source: name.to_string(),
            _lib: lib,
        })
    }
}

/// The output, handed to parallel tasks that each write their own columns.
#[derive(Clone, Copy)]
struct OutPtr(*mut bf16);
// SAFETY: every task writes only its own columns (see `Bf16Gemm::gemm`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The output from element `i` on (a method, so closures capture the whole wrapper).
    ///
    /// # Safety
    /// `i` is within the output.
    unsafe fn at(self, i: usize) -> *mut bf16 {
        self.0.add(i)
    }
}

thread_local! {
    /// Each thread's f32 accumulator tile, kept between calls: a fresh one per call would be
    /// page-faulted and zeroed anew (tens of MB for a prompt's MLP).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl Bf16Gemm {
    /// `out (m, n) = a (m, k) · b (k, n) + bias`, accumulated in f32 and rounded once to bf16;
    /// `out` is row-major with `n` columns. The columns are split over the current rayon pool:
    /// one slice of `b` per thread for prompts (each thread's MKL call packs only its slice,
    /// once), small slices for decoding's few rows (balance).
    pub fn gemm(
        &self,
        (m, n, k): (usize, usize, usize),
        a: Operand,
        b: Operand,
        bias: Option<&[f32]>,
        out: &mut [bf16],
    ) {
        assert!(out.len() >= m * n, "output too small");
        assert!(a.data.len() >= extent(m, k, a) && b.data.len() >= extent(k, n, b));
        assert!(
            bias.is_none_or(|bias| bias.len() == n),
            "bias of the wrong length"
        );
        if m == 0 || n == 0 {
            return;
        }
        let per_task = if m <= FEW_ROWS {
            COLS_PER_SMALL_TASK
        } else {
            n.div_ceil(rayon::current_num_threads().max(1))
                .next_multiple_of(64)
        };
        let dst = OutPtr(out.as_mut_ptr());
        (0..n.div_ceil(per_task)).into_par_iter().for_each(|t| {
            let c0 = t * per_task;
            let cols = per_task.min(n - c0);
            SCRATCH.with_borrow_mut(|tile| {
                // Grown, never cleared: with beta = 0 MKL writes every element without reading.
                if tile.len() < m * cols {
                    tile.resize(m * cols, 0.0);
                }
                let tile = &mut tile[..m * cols];
                if k > 0 {
                    // SAFETY: `tile` holds m × cols; `b` from column c0 stays in bounds.
                    unsafe { self.call(m, cols, k, a, offset_cols(b, c0), tile.as_mut_ptr(), cols) }
                } else {
                    tile.fill(0.0);
                }
                for (i, row) in tile.chunks(cols).enumerate() {
                    // SAFETY: row i, columns c0..c0+cols of `out` belong to this task alone.
                    let dst = unsafe { std::slice::from_raw_parts_mut(dst.at(i * n + c0), cols) };
                    match bias {
                        Some(bias) => {
                            for ((d, &v), &b) in dst.iter_mut().zip(row).zip(&bias[c0..]) {
                                *d = bf16::from_f32(v + b);
                            }
                        }
                        None => {
                            for (d, &v) in dst.iter_mut().zip(row) {
                                *d = bf16::from_f32(v);
                            }
                        }
                    }
                }
            })
        });
    }

    /// One MKL call on raw parts.
    #[allow(clippy::too_many_arguments)]
    unsafe fn call(
        &self,
        m: usize,
        n: usize,
        k: usize,
        a: Operand,
        b: Operand,
        c: *mut f32,
        ldc: usize,
    ) {
        let trans = |o: Operand| if o.transposed { TRANS } else { NO_TRANS };
        (self.gemm)(
            ROW_MAJOR,
            trans(a),
            trans(b),
            m as i32,
            n as i32,
            k as i32,
            1.0,
            a.data.as_ptr().cast(),
            a.ld as i32,
            b.data.as_ptr().cast(),
            b.ld as i32,
            0.0,
            c,
            ldc as i32,
        )
    }
}

/// Elements an operand of `rows × cols` spans.
fn extent(rows: usize, cols: usize, o: Operand) -> usize {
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

/// The operand from its column `c` on.
fn offset_cols(o: Operand, c: usize) -> Operand {
    let at = if o.transposed { c * o.ld } else { c };
    Operand {
        data: &o.data[at..],
        ..o
    }
}

/// Whether products of `t` run through MKL: a bf16 CPU tensor, MKL loaded.
pub fn handles(t: &Tensor) -> bool {
    t.dtype() == DType::BF16 && matches!(t.device(), Device::Cpu) && get().is_ok()
}

/// `a (…, m, k) · b (…, k, n)`: through MKL when both are bf16 CPU tensors with the same
/// leading dimensions and MKL is loaded, else candle's `matmul`.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let same_batch = a.rank() >= 2 && a.rank() == b.rank() && {
        let r = a.rank();
        a.dims()[..r - 2] == b.dims()[..r - 2] && a.dim(D::Minus1)? == b.dim(D::Minus2)?
    };
    let Ok(mkl) = get() else {
        return a.matmul(b);
    };
    if !(same_batch && handles(a) && handles(b)) {
        return a.matmul(b);
    }
    let r = a.rank();
    let (m, k, n) = (a.dims()[r - 2], a.dims()[r - 1], b.dims()[r - 1]);
    let batch: usize = a.dims()[..r - 2].iter().product();
    let (a_mat, a_t) = matrix_view(a)?;
    let (b_mat, b_t) = matrix_view(b)?;
    let mut c = vec![bf16::ZERO; batch * m * n];
    with_bf16(&a_mat, |a_all| {
        with_bf16(&b_mat, |b_all| {
            c.par_chunks_mut((m * n).max(1))
                .enumerate()
                .for_each(|(i, c)| {
                    let a = Operand {
                        data: &a_all[i * m * k..(i + 1) * m * k],
                        transposed: a_t,
                        ld: if a_t { m } else { k },
                    };
                    let b = Operand {
                        data: &b_all[i * k * n..(i + 1) * k * n],
                        transposed: b_t,
                        ld: if b_t { k } else { n },
                    };
                    mkl.gemm((m, n, k), a, b, None, c);
                })
        })
    })??;
    let mut shape = a.dims().to_vec();
    shape[r - 1] = n;
    Tensor::from_vec(c, shape, &Device::Cpu)
}

/// `x (…, k) · wᵀ + bias` for a weight `w (n, k)`, through MKL (see [`handles`]). The bias is
/// added in f32 before the one rounding to bf16, as PyTorch's fused `addmm` does.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Tensor> {
    let mkl = get().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
    let (n, k) = w.dims2()?;
    let mut shape = x.dims().to_vec();
    let last = shape.len() - 1;
    if shape[last] != k {
        candle_core::bail!("linear layer of input size {k} got rows of {}", shape[last]);
    }
    let m = x.elem_count() / k.max(1);
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let bias = bias
        .map(|b| b.to_dtype(DType::F32)?.to_vec1::<f32>())
        .transpose()?;
    if bias.as_ref().is_some_and(|b| b.len() != n) {
        candle_core::bail!("bias of the wrong length for {n} outputs");
    }
    let mut c = vec![bf16::ZERO; m * n];
    with_bf16(&x, |xs| {
        with_bf16(&w, |ws| {
            let a = Operand {
                data: xs,
                transposed: false,
                ld: k,
            };
            let b = Operand {
                data: ws,
                transposed: true,
                ld: k,
            };
            mkl.gemm((m, n, k), a, b, bias.as_deref(), &mut c);
        })
    })??;
    shape[last] = n;
    Tensor::from_vec(c, shape, &Device::Cpu)
}

/// Additive f32 mask rows for [`scaled_softmax`]: `row_of(r)` names the row of `values` (each the
/// length of a score row) that score row `r` takes.
#[derive(Clone, Copy)]
pub struct RowMask<'a> {
    pub values: &'a [f32],
    pub row_of: &'a (dyn Fn(usize) -> usize + Sync),
}

/// `softmax(round(scores · scale) + mask)` over the last dimension of bf16 `scores`, in f32,
/// rounded once to bf16: what `(scores * scale).to_dtype(f32) + mask → softmax → to_dtype(bf16)`
/// computes (as transformers' eager attention does), in one pass and one allocation instead of
/// four (for a full-attention vision block the scores are hundreds of MB).
pub fn scaled_softmax(
    scores: &Tensor,
    scale: f64,
    mask: Option<RowMask>,
) -> candle_core::Result<Tensor> {
    let cols = scores.dim(D::Minus1)?;
    let scores = scores.contiguous()?;
    let mut out = vec![bf16::ZERO; scores.elem_count()];
    let scale = scale as f32;
    with_bf16(&scores, |s| {
        out.par_chunks_mut(cols.max(1))
            .zip(s.par_chunks(cols.max(1)))
            .enumerate()
            .for_each(|(r, (out, row))| {
                let mask = mask.map(|m| &m.values[(m.row_of)(r) * cols..][..cols]);
                softmax_row(row, scale, mask, out)
            })
    })?;
    Tensor::from_vec(out, scores.dims(), &Device::Cpu)
}

fn softmax_row(row: &[bf16], scale: f32, mask: Option<&[f32]>, out: &mut [bf16]) {
    let mut x: Vec<f32> = row
        .iter()
        .map(|&v| bf16::from_f32(v.to_f32() * scale).to_f32())
        .collect();
    if let Some(mask) = mask {
        x.iter_mut().zip(mask).for_each(|(x, m)| *x += m);
    }
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        // Every key masked: candle's softmax gives NaN here too; the row is never read.
        out.fill(bf16::NAN);
        return;
    }
    let mut sum = 0f32;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for (o, v) in out.iter_mut().zip(&x) {
        *o = bf16::from_f32(v / sum);
    }
}

/// `t` as stored matrices: itself when contiguous, its transpose (flag set) when that is
/// contiguous (as `k.t()` of a contiguous `k`), else a contiguous copy.
fn matrix_view(t: &Tensor) -> candle_core::Result<(Tensor, bool)> {
    if t.is_contiguous() {
        return Ok((t.clone(), false));
    }
    let swapped = t.transpose(D::Minus1, D::Minus2)?;
    if swapped.is_contiguous() {
        return Ok((swapped, true));
    }
    Ok((t.contiguous()?, false))
}

/// Runs `f` on the contiguous bf16 values of a CPU tensor, without copying them.
fn with_bf16<R>(t: &Tensor, f: impl FnOnce(&[bf16]) -> R) -> candle_core::Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("not a CPU tensor");
    };
    let all = cpu.as_slice::<bf16>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(f(&all[start..end])),
        None => candle_core::bail!("tensor is not contiguous"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<bf16> {
        (0..n)
            .map(|i| bf16::from_f32(((i * 2654435761 + seed * 131) % 1000) as f32 / 500.0 - 1.0))
            .collect()
    }

    /// Plain f32 sums of the bf16 values: MKL accumulates in f32, so only the order differs.
    fn reference(m: usize, n: usize, k: usize, a: &[bf16], b: &[bf16], b_t: bool) -> Vec<f32> {
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k)
                    .map(|p| {
                        let bv = if b_t { b[j * k + p] } else { b[p * n + j] };
                        a[i * k + p].to_f32() * bv.to_f32()
                    })
                    .sum();
            }
        }
        c
    }

    #[test]
    fn matches_f32_sums_in_every_split_and_layout() {
        // Not a pass in disguise where MKL is missing: the CI fetches it (tools/fetch-mkl.sh)
        // and sets LKALERT_REQUIRE_MKL, which fails these tests on a bf16 CPU without it.
        if !mkl_or_skip() {
            return;
        }
        let mkl = get().unwrap();
        // Decoding shapes (small column tasks, n not a multiple of them), prompt shapes (one
        // slice per thread) and an empty inner dimension.
        for (m, n, k) in [
            (1, 700, 96),
            (3, 300, 130),
            (150, 40, 64),
            (257, 3, 17),
            (40, 1000, 0),
        ] {
            let a = values(m * k, 1);
            for b_t in [true, false] {
                let b = values(k * n, 2);
                let b_op = Operand {
                    data: &b,
                    transposed: b_t,
                    ld: if b_t { k } else { n },
                };
                let a_op = Operand {
                    data: &a,
                    transposed: false,
                    ld: k,
                };
                let bias: Vec<f32> = (0..n).map(|j| j as f32 * 0.01).collect();
                let mut c = vec![bf16::NAN; m * n];
                mkl.gemm((m, n, k), a_op, b_op, Some(&bias), &mut c);
                let want = reference(m, n, k, &a, &b, b_t);
                // Each sum rounded once to bf16: within one unit in the last place of the f32
                // sum (the summation order differs from the reference's).
                for (i, (got, want)) in c.iter().zip(&want).enumerate() {
                    let want = want + bias[i % n];
                    let ulp = bf16::from_f32(want.abs()).to_f32() / 128.0;
                    assert!(
                        (got.to_f32() - want).abs() <= ulp.max(1e-3),
                        "m={m} n={n} k={k} b_t={b_t} at {i}: {got} vs {want}"
                    );
                }
            }
        }
    }

    fn mkl_or_skip() -> bool {
        match get() {
            Ok(_) => true,
            Err(why) => {
                assert!(
                    std::env::var_os("LKALERT_REQUIRE_MKL").is_none() || !cpu_has_bf16(),
                    "MKL was required: {why}"
                );
                eprintln!("skipped: {why}");
                false
            }
        }
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a.to_dtype(DType::F32).unwrap() - b.to_dtype(DType::F32).unwrap()).unwrap();
        d.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn scaled_softmax_matches_the_unfused_ops() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let scores = Tensor::from_vec(values(2 * 3 * 37, 7), (2, 3, 37), &dev)?;
        let scale = 0.37;
        let expected =
            candle_nn::ops::softmax_last_dim(&(scores.clone() * scale)?.to_dtype(DType::F32)?)?;
        let ours = scaled_softmax(&scores, scale, None)?;
        assert_eq!(ours.dtype(), DType::BF16);
        // One rounding to bf16 of values below 1: within 2^-9.
        assert!(max_diff(&ours, &expected) <= 1.0 / 512.0);
        // A mask per (batch, row) broadcast over the middle dimension.
        let mask: Vec<f32> = (0..2 * 37)
            .map(|i| if i % 5 == 0 { f32::NEG_INFINITY } else { 0.0 })
            .collect();
        let mask_t = Tensor::from_slice(&mask, (2, 1, 37), &dev)?;
        let expected = candle_nn::ops::softmax_last_dim(
            &(scores.clone() * scale)?
                .to_dtype(DType::F32)?
                .broadcast_add(&mask_t)?,
        )?;
        let at = |r: usize| r / 3;
        let ours = scaled_softmax(
            &scores,
            scale,
            Some(RowMask {
                values: &mask,
                row_of: &at,
            }),
        )?;
        assert!(max_diff(&ours, &expected) <= 1.0 / 512.0);
        Ok(())
    }

    #[test]
    fn tensor_products_match_candle_for_plain_and_transposed_operands() -> candle_core::Result<()> {
        if !mkl_or_skip() {
            return Ok(());
        }
        let dev = Device::Cpu;
        let t = |n: usize, shape: &[usize], seed| Tensor::from_vec(values(n, seed), shape, &dev);
        // Attention's q · kᵀ: k stored (b, h, l, d) and transposed as a view.
        let q = t(2 * 3 * 5 * 16, &[2, 3, 5, 16], 1)?;
        let k = t(2 * 3 * 7 * 16, &[2, 3, 7, 16], 2)?;
        let ours = matmul(&q, &k.t()?)?;
        let theirs = q
            .to_dtype(DType::F32)?
            .matmul(&k.to_dtype(DType::F32)?.t()?)?;
        assert_eq!(ours.dims(), &[2, 3, 5, 7]);
        assert_eq!(ours.dtype(), DType::BF16);
        // One bf16 rounding of the f32 result: at most half a unit in the last place.
        assert!(
            max_diff(&ours, &theirs) < 0.04,
            "{}",
            max_diff(&ours, &theirs)
        );
        // probs · v, both plain.
        let v = t(2 * 3 * 7 * 16, &[2, 3, 7, 16], 3)?;
        let ours = matmul(&ours, &v)?;
        let theirs = theirs
            .to_dtype(DType::BF16)?
            .to_dtype(DType::F32)?
            .matmul(&v.to_dtype(DType::F32)?)?;
        assert!(
            max_diff(&ours, &theirs) < 0.1,
            "{}",
            max_diff(&ours, &theirs)
        );
        // A linear layer: x (1, 4, k) · wᵀ.
        let x = t(4 * 33, &[1, 4, 33], 4)?;
        let w = t(9 * 33, &[9, 33], 5)?;
        let bias = t(9, &[9], 6)?;
        let ours = linear(&x, &w, Some(&bias))?;
        let theirs = x
            .to_dtype(DType::F32)?
            .broadcast_matmul(&w.to_dtype(DType::F32)?.t()?)?
            .broadcast_add(&bias.to_dtype(DType::F32)?)?;
        assert_eq!(ours.dims(), &[1, 4, 9]);
        assert!(
            max_diff(&ours, &theirs) < 0.05,
            "{}",
            max_diff(&ours, &theirs)
        );
        Ok(())
    }
}
