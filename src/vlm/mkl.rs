//! Intel MKL, loaded at run time: its f32 GEMM (prompt-sized f32 products, and the widened
//! tiles of [`super::bf16`]) and its native bf16 GEMM (`cblas_gemm_bf16bf16f32`, AVX512_BF16 or
//! AMX tiles, f32 accumulation, as PyTorch's oneDNN) on CPUs with bf16 instructions. Which
//! products come here is decided by [`super::products`] and [`super::bf16`]; this module only
//! loads the library and makes its calls.
//!
//! MKL is not linked: it is found at run time — the library named by `LKALERT_MKL`, else
//! `libmkl_rt.so.3` / `.so.2` / `.so` on the loader's path (the PyPI `mkl` wheel, Debian's
//! `libmkl-rt`; `tools/fetch-mkl.sh` installs one). Without it every product is candle's.
//!
//! MKL runs single-threaded here (its sequential layer, which needs no OpenMP runtime); the
//! products are split over the caller's rayon threads, so a worker's thread budget holds.

use std::sync::OnceLock;

use half::bf16;
use rayon::prelude::*;

use super::tiles::{bf16_tiles, cols_per_task, fits, offset_cols, offset_rows, Operand, OutPtr};

pub(super) const ROW_MAJOR: i32 = 101;
pub(super) const NO_TRANS: i32 = 111;
pub(super) const TRANS: i32 = 112;
/// `CblasPacked`: the operand was packed by `cblas_gemm_bf16bf16f32_pack`.
pub(super) const PACKED: i32 = 151;
/// `CblasBMatrix`: the operand packed is the right-hand one.
pub(super) const B_MATRIX: i32 = 162;
const MKL_THREADING_SEQUENTIAL: i32 = 1;
const MKL_INTERFACE_LP64: i32 = 0;

pub(super) type GemmBf16 = unsafe extern "C" fn(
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

/// `cblas_gemm_bf16bf16f32_pack_get_size`: bytes to hold a packed operand.
type PackSizeBf16 = unsafe extern "C" fn(identifier: i32, m: i32, n: i32, k: i32) -> usize;

/// `cblas_gemm_bf16bf16f32_pack`: an operand copied into MKL's own layout.
type PackBf16 = unsafe extern "C" fn(
    layout: i32,
    identifier: i32,
    trans: i32,
    m: i32,
    n: i32,
    k: i32,
    src: *const u16,
    ld: i32,
    dest: *mut u16,
);

/// MKL's bf16 GEMM on a right-hand side packed once (MKL 2021 or later).
#[derive(Clone, Copy)]
pub(super) struct PackedApi {
    pub(super) size: PackSizeBf16,
    pub(super) pack: PackBf16,
    /// `cblas_gemm_bf16bf16f32_compute`: the GEMM's signature, `trans_b` = [`PACKED`].
    pub(super) compute: GemmBf16,
}

type Sgemm = unsafe extern "C" fn(
    layout: i32,
    trans_a: i32,
    trans_b: i32,
    m: i32,
    n: i32,
    k: i32,
    alpha: f32,
    a: *const f32,
    lda: i32,
    b: *const f32,
    ldb: i32,
    beta: f32,
    c: *mut f32,
    ldc: i32,
);

/// MKL's GEMMs, loaded.
pub struct Mkl {
    /// `None` in an MKL too old to have it.
    gemm_bf16: Option<GemmBf16>,
    /// The bf16 GEMM on packed weights ([`super::packed`]); `None` in an MKL too old to have it.
    pub(super) packed_bf16: Option<PackedApi>,
    sgemm: Sgemm,
    /// Where it was loaded from, for the log.
    pub source: String,
    _lib: libloading::Library,
}

impl Mkl {
    /// Whether this MKL multiplies bf16 weights packed once ([`super::packed`]).
    pub fn has_packed_bf16(&self) -> bool {
        self.packed_bf16.is_some()
    }
}

/// The loaded library, or why there is none (the first call decides).
pub fn get() -> Result<&'static Mkl, &'static str> {
    static LOADED: OnceLock<Result<Mkl, String>> = OnceLock::new();
    LOADED.get_or_init(load).as_ref().map_err(|e| e.as_str())
}

/// MKL for native bf16 products: loaded, with its bf16 GEMM, on a CPU with bf16 instructions.
pub fn bf16() -> Result<&'static Mkl, &'static str> {
    if !cpu_has_bf16() {
        return Err("the CPU has no bf16 instructions (AVX512_BF16)");
    }
    let mkl = get()?;
    match mkl.gemm_bf16 {
        Some(_) => Ok(mkl),
        None => Err("this MKL has no bf16 GEMM (MKL 2020 or later needed)"),
    }
}

/// A dimension as MKL's 32-bit (LP64) interface takes it.
pub(super) fn int(x: usize) -> i32 {
    i32::try_from(x).expect("matrix dimension beyond MKL's 32-bit interface")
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

fn load() -> Result<Mkl, String> {
    if !cfg!(target_arch = "x86_64") {
        return Err("MKL is x86-64 only".into());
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

fn bind(lib: libloading::Library, name: &str) -> Result<Mkl, String> {
    // SAFETY: the symbols have these C signatures in every MKL that exports them (mkl_cblas.h,
    // mkl_service.h; the LP64 interface, set below).
    unsafe {
        let layer = |symbol: &[u8], value: i32| -> Result<(), String> {
            let set = lib
                .get::<unsafe extern "C" fn(i32) -> i32>(symbol)
                .map_err(|e| format!("{name}: {e}"))?;
            // Both return the layer in force; an environment variable (MKL_INTERFACE_LAYER,
            // MKL_THREADING_LAYER) set before may win, and then MKL is not used.
            match set(value) {
                v if v == value => Ok(()),
                v => Err(format!(
                    "{name}: {} is {v}, not {value}",
                    String::from_utf8_lossy(&symbol[..symbol.len() - 1])
                )),
            }
        };
        // 32-bit integers (the signatures below), and no threads of MKL's own.
        layer(b"MKL_Set_Interface_Layer\0", MKL_INTERFACE_LP64)?;
        layer(b"MKL_Set_Threading_Layer\0", MKL_THREADING_SEQUENTIAL)?;
        let sgemm = *lib
            .get::<Sgemm>(b"cblas_sgemm\0")
            .map_err(|e| format!("{name}: {e}"))?;
        let gemm_bf16 = lib
            .get::<GemmBf16>(b"cblas_gemm_bf16bf16f32\0")
            .ok()
            .map(|f| *f);
        let packed_bf16 = (|| {
            Some(PackedApi {
                size: *lib
                    .get::<PackSizeBf16>(b"cblas_gemm_bf16bf16f32_pack_get_size\0")
                    .ok()?,
                pack: *lib.get::<PackBf16>(b"cblas_gemm_bf16bf16f32_pack\0").ok()?,
                compute: *lib
                    .get::<GemmBf16>(b"cblas_gemm_bf16bf16f32_compute\0")
                    .ok()?,
            })
        })();
        // MKL loads its core and kernel libraries on the first product, and exits the
        // process if one is missing: make that first product now, at load, not mid-request.
        let (x, mut y) = (1f32, 0f32);
        sgemm(
            ROW_MAJOR, NO_TRANS, NO_TRANS, 1, 1, 1, 1.0, &x, 1, &x, 1, 0.0, &mut y, 1,
        );
        if y != 1.0 {
            return Err(format!("{name}: a 1×1 product gave {y}"));
        }
        Ok(Mkl {
            gemm_bf16,
            packed_bf16,
            sgemm,
            source: name.to_string(),
            _lib: lib,
        })
    }
}

impl Mkl {
    /// `out (m, n) = a (m, k) · b (k, n) + bias` in f32; `out` is row-major with `n` columns.
    /// The columns are split over the current rayon pool ([`cols_per_task`]).
    pub fn sgemm(
        &self,
        (m, n, k): (usize, usize, usize),
        a: Operand<f32>,
        b: Operand<f32>,
        bias: Option<&[f32]>,
        out: &mut [f32],
    ) {
        assert!(out.len() >= m * n, "output too small");
        assert!(fits(m, k, a) && fits(k, n, b), "operand out of bounds");
        assert!(
            bias.is_none_or(|bias| bias.len() == n),
            "bias of the wrong length"
        );
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            out[..m * n].fill(0.0);
        }
        let per_task = cols_per_task(m, n);
        let dst = OutPtr(out.as_mut_ptr());
        (0..n.div_ceil(per_task)).into_par_iter().for_each(|t| {
            let c0 = t * per_task;
            let cols = per_task.min(n - c0);
            let trans = |transposed| if transposed { TRANS } else { NO_TRANS };
            if k > 0 {
                let b = offset_cols(b, c0);
                // SAFETY: MKL writes rows 0..m, columns c0..c0+cols of `out` (ldc = n), this
                // task's alone; `a` and `b` are in bounds (checked above).
                unsafe {
                    (self.sgemm)(
                        ROW_MAJOR,
                        trans(a.transposed),
                        trans(b.transposed),
                        int(m),
                        int(cols),
                        int(k),
                        1.0,
                        a.data.as_ptr(),
                        int(a.ld),
                        b.data.as_ptr(),
                        int(b.ld),
                        0.0,
                        dst.at(c0),
                        int(n),
                    )
                }
            }
            if let Some(bias) = bias {
                for i in 0..m {
                    // SAFETY: row i, columns c0..c0+cols belong to this task alone.
                    let row = unsafe { std::slice::from_raw_parts_mut(dst.at(i * n + c0), cols) };
                    row.iter_mut().zip(&bias[c0..]).for_each(|(v, b)| *v += b);
                }
            }
        });
    }

    /// `tile (m, n) = a (m, k) · btᵀ` in f32, one call on this thread, for a row-major `a` and
    /// `bt (n, k)` (the widened tiles of [`super::bf16`]).
    pub fn sgemm_tile(
        &self,
        (m, n, k): (usize, usize, usize),
        a: &[f32],
        bt: &[f32],
        tile: &mut [f32],
    ) {
        assert!(a.len() >= m * k && bt.len() >= n * k && tile.len() >= m * n);
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            tile[..m * n].fill(0.0);
            return;
        }
        // SAFETY: the three buffers hold what MKL reads and writes (checked above).
        unsafe {
            (self.sgemm)(
                ROW_MAJOR,
                NO_TRANS,
                TRANS,
                int(m),
                int(n),
                int(k),
                1.0,
                a.as_ptr(),
                int(k),
                bt.as_ptr(),
                int(k),
                0.0,
                tile.as_mut_ptr(),
                int(n),
            )
        }
    }

    /// `out (m, n) = a (m, k) · b (k, n) + bias`, accumulated in f32 and rounded once to bf16;
    /// `out` is row-major with `n` columns. The columns are split over the current rayon pool
    /// ([`cols_per_task`]). Panics without a bf16 GEMM (see [`bf16`]).
    pub fn gemm_bf16(
        &self,
        (m, n, k): (usize, usize, usize),
        a: Operand<bf16>,
        b: Operand<bf16>,
        bias: Option<&[f32]>,
        out: &mut [bf16],
    ) {
        let gemm = self.gemm_bf16.expect("MKL without a bf16 GEMM");
        assert!(out.len() >= m * n, "output too small");
        assert!(fits(m, k, a) && fits(k, n, b), "operand out of bounds");
        assert!(
            bias.is_none_or(|bias| bias.len() == n),
            "bias of the wrong length"
        );
        if m == 0 || n == 0 {
            return;
        }
        let per_task = cols_per_task(m, n);
        let tasks: Vec<(usize, usize)> = (0..n)
            .step_by(per_task)
            .map(|c0| (c0, per_task.min(n - c0)))
            .collect();
        bf16_tiles((m, n, k), &tasks, bias, out, |task, r0, rows, tile| {
            let (c0, cols) = tasks[task];
            let (a, b) = (offset_rows(a, r0), offset_cols(b, c0));
            // SAFETY: `tile` holds rows × cols; `a` from row r0 and `b` from column c0 stay
            // in bounds (checked above).
            unsafe { call_bf16(gemm, rows, cols, k, a, b, tile.as_mut_ptr()) }
        });
    }
}

/// One bf16 MKL call on raw parts, into a tile of `n` columns.
unsafe fn call_bf16(
    gemm: GemmBf16,
    m: usize,
    n: usize,
    k: usize,
    a: Operand<bf16>,
    b: Operand<bf16>,
    c: *mut f32,
) {
    let trans = |transposed| if transposed { TRANS } else { NO_TRANS };
    gemm(
        ROW_MAJOR,
        trans(a.transposed),
        trans(b.transposed),
        int(m),
        int(n),
        int(k),
        1.0,
        a.data.as_ptr().cast(),
        int(a.ld),
        b.data.as_ptr().cast(),
        int(b.ld),
        0.0,
        c,
        int(n),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::vlm::tiles::test_support::{assert_bf16_product, bf16_values as values};

    #[test]
    fn matches_f32_sums_in_every_split_and_layout() {
        // Not a pass in disguise where MKL is missing: the CI fetches it (tools/fetch-mkl.sh)
        // and sets LKALERT_REQUIRE_MKL, which fails these tests on a bf16 CPU without it.
        if !mkl_or_skip() {
            return;
        }
        let mkl = bf16().unwrap();
        // Decoding shapes (small column tasks, n not a multiple of them), prompt shapes (one
        // slice per thread) and an empty inner dimension.
        for (m, n, k) in [
            (1, 700, 96),
            (3, 300, 130),
            (150, 40, 64),
            (257, 3, 17),
            (600, 70, 24),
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
                mkl.gemm_bf16((m, n, k), a_op, b_op, Some(&bias), &mut c);
                assert_bf16_product((m, n, k), (&a, &b, b_t), &bias, &c, &format!("b_t={b_t}"));
            }
        }
    }

    /// Native bf16 here; else `false` (skipped), or a failure where the CI required MKL.
    fn mkl_or_skip() -> bool {
        match bf16() {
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
}
