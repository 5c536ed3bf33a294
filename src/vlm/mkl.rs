//! Matrix products on the CPU through Intel MKL, loaded at run time: its f32 GEMM for prompts,
//! and its native bf16 GEMM (`cblas_gemm_bf16bf16f32`) on CPUs with bf16 instructions.
//!
//! candle's CPU backend widens bf16 operands to f32 inside every product, which makes a bf16
//! decoder many times slower than f32; MKL multiplies bf16 directly (AVX512_BF16 or AMX tiles,
//! f32 accumulation, as PyTorch's oneDNN does), so a bf16 pack computes in bf16 where the CPU
//! has bf16 instructions and MKL loads ([`super::dtype`]). In f32, MKL's GEMM (the one PyTorch
//! uses on Intel CPUs) is faster than candle's on prompt-sized products; decoding's few rows keep
//! the project's own matrix-vector kernels ([`super::linear`]), whose rows do not depend on the
//! batch.
//!
//! MKL is not linked: it is found at run time — the library named by `LKALERT_MKL`, else
//! `libmkl_rt.so.3` / `.so.2` / `.so` on the loader's path (the PyPI `mkl` wheel, Debian's
//! `libmkl-rt`; `tools/fetch-mkl.sh` installs one). Without it every product is candle's.
//!
//! MKL runs single-threaded here (its sequential layer, which needs no OpenMP runtime); the
//! products are split over the caller's rayon threads, so a worker's thread budget holds.

use std::sync::OnceLock;

use candle_core::{DType, Device, Tensor, D};
use half::bf16;
use rayon::prelude::*;

use super::kernels::with_cpu_slice as with_slice;

pub(super) const ROW_MAJOR: i32 = 101;
pub(super) const NO_TRANS: i32 = 111;
pub(super) const TRANS: i32 = 112;
/// `CblasPacked`: the operand was packed by `cblas_gemm_bf16bf16f32_pack`.
pub(super) const PACKED: i32 = 151;
/// `CblasBMatrix`: the operand packed is the right-hand one.
pub(super) const B_MATRIX: i32 = 162;
const MKL_THREADING_SEQUENTIAL: i32 = 1;
const MKL_INTERFACE_LP64: i32 = 0;

/// Products with more rows than this go to MKL in f32; fewer stay on candle (attention of short
/// prompts) or the decoding kernels.
pub const F32_MIN_ROWS: usize = 8;

/// Columns of the output per parallel task when the output has few rows (decoding: a few rows
/// against a large weight): small enough to balance the threads.
const COLS_PER_SMALL_TASK: usize = 256;
/// Up to this many rows an output counts as few.
const FEW_ROWS: usize = 16;
/// Rows of a bf16 product's f32 accumulator tile per MKL call.
pub(super) const TILE_ROWS: usize = 512;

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

thread_local! {
    static CANDLE_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every product on this thread left to candle, as where MKL is missing (the
/// tests check both paths in one process). Weights loaded under it stay plain; a layer packed
/// before ([`super::packed`]) still multiplies through MKL, the only code that reads its layout.
pub fn with_candle_products<R>(f: impl FnOnce() -> R) -> R {
    with_flag_set(&CANDLE_ONLY, f)
}

/// Runs `f` with a thread's flag set, and puts it back however `f` ends (a failed test's
/// panic included).
pub(super) fn with_flag_set<R>(
    flag: &'static std::thread::LocalKey<std::cell::Cell<bool>>,
    f: impl FnOnce() -> R,
) -> R {
    struct Restore(&'static std::thread::LocalKey<std::cell::Cell<bool>>, bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            self.0.set(self.1);
        }
    }
    let _restore = Restore(flag, flag.replace(true));
    f()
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

/// The output, handed to parallel tasks that each write their own columns.
struct OutPtr<T>(*mut T);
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
    unsafe fn at(self, i: usize) -> *mut T {
        self.0.add(i)
    }
}

/// Columns per parallel task: one slice of `b` per thread for prompts (each thread's MKL call
/// packs only its slice, once), small slices for decoding's few rows (balance).
fn cols_per_task(m: usize, n: usize) -> usize {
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
    pub fn sgemm_tile(&self, (m, n, k): (usize, usize, usize), a: &[f32], bt: &[f32], tile: &mut [f32]) {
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

/// A bf16 product `out (m, n)` made in column tasks (`tasks`: first column, columns) over the
/// current rayon pool, each task in row blocks of at most [`TILE_ROWS`]: `call(task, r0, rows,
/// tile)` fills the f32 tile (rows × the task's columns) for rows `r0..r0 + rows`, which is then
/// rounded once to bf16 into `out`, with the bias added in f32 first. `k` = 0 gives zeros.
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
                }
            })
        });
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

/// Whether an operand of `rows × cols` is laid out as MKL requires: rows at least as long as
/// what they store, and its elements within the slice.
fn fits<T>(rows: usize, cols: usize, o: Operand<T>) -> bool {
    if rows == 0 || cols == 0 {
        return true; // nothing is read (no MKL call is made)
    }
    let stored_cols = if o.transposed { rows } else { cols };
    o.ld >= stored_cols && o.data.len() >= extent(rows, cols, o)
}

/// Elements an operand of `rows × cols` spans.
fn extent<T>(rows: usize, cols: usize, o: Operand<T>) -> usize {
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
fn offset_rows<T>(o: Operand<'_, T>, r: usize) -> Operand<'_, T> {
    let at = if o.transposed { r } else { r * o.ld };
    Operand {
        data: &o.data[at..],
        ..o
    }
}

/// The operand from its column `c` on.
fn offset_cols<T>(o: Operand<'_, T>, c: usize) -> Operand<'_, T> {
    let at = if o.transposed { c * o.ld } else { c };
    Operand {
        data: &o.data[at..],
        ..o
    }
}

fn enabled_here() -> bool {
    !CANDLE_ONLY.get()
}

/// Whether bf16 products of `t` are made here rather than by candle: a bf16 CPU tensor, on a
/// CPU where [`super::bf16::plan`] has kernels for them (MKL's native ones or our own).
pub fn handles_bf16(t: &Tensor) -> bool {
    t.dtype() == DType::BF16
        && matches!(t.device(), Device::Cpu)
        && enabled_here()
        && super::bf16::plan().is_ok()
}

/// Whether f32 products of `t` with `rows` rows run through MKL.
fn handles_f32(t: &Tensor, rows: usize) -> bool {
    t.dtype() == DType::F32
        && matches!(t.device(), Device::Cpu)
        && rows > F32_MIN_ROWS
        && enabled_here()
        && get().is_ok()
}

/// An element type MKL multiplies here.
trait Elem: candle_core::WithDType + Send + Sync {
    const ZERO: Self;
    /// The product by the kernels that take this type (MKL's f32 GEMM; [`super::bf16`]).
    fn product(
        dims: (usize, usize, usize),
        a: Operand<Self>,
        b: Operand<Self>,
        bias: Option<&[f32]>,
        out: &mut [Self],
    );
    /// `self · scale` rounded to this type, as PyTorch multiplies a tensor by a Python float
    /// (in f32, one rounding; candle would round the scale to bf16 first).
    fn scaled(self, scale: f32) -> f32;
    fn store(v: f32) -> Self;
}

impl Elem for f32 {
    const ZERO: Self = 0.0;
    fn product(
        dims: (usize, usize, usize),
        a: Operand<f32>,
        b: Operand<f32>,
        bias: Option<&[f32]>,
        out: &mut [f32],
    ) {
        get()
            .expect("f32 products are taken only where MKL loaded")
            .sgemm(dims, a, b, bias, out)
    }
    fn scaled(self, scale: f32) -> f32 {
        self * scale
    }
    fn store(v: f32) -> Self {
        v
    }
}

impl Elem for bf16 {
    const ZERO: Self = bf16::ZERO;
    fn product(
        dims: (usize, usize, usize),
        a: Operand<bf16>,
        b: Operand<bf16>,
        bias: Option<&[f32]>,
        out: &mut [bf16],
    ) {
        super::bf16::product(dims, a, b, bias, out)
    }
    fn scaled(self, scale: f32) -> f32 {
        bf16::from_f32(self.to_f32() * scale).to_f32()
    }
    fn store(v: f32) -> Self {
        bf16::from_f32(v)
    }
}

/// The element type MKL multiplies a product in.
#[derive(Clone, Copy)]
enum Precision {
    Bf16,
    F32,
}

/// Whether MKL takes the batched product `a · b` (see [`matmul`]), and in which precision.
fn takes_product(a: &Tensor, b: &Tensor) -> candle_core::Result<Option<Precision>> {
    let r = a.rank();
    let same_batch = r >= 2
        && b.rank() == r
        && a.dims()[..r - 2] == b.dims()[..r - 2]
        && a.dim(D::Minus1)? == b.dim(D::Minus2)?
        && a.dtype() == b.dtype();
    if !same_batch {
        return Ok(None);
    }
    if handles_bf16(a) {
        return Ok(Some(Precision::Bf16));
    }
    Ok(handles_f32(a, a.dims()[r - 2]).then_some(Precision::F32))
}

/// The batched product's values, row-major `(…, m, n)`.
fn batched<T: Elem>(a: &Tensor, b: &Tensor) -> candle_core::Result<Vec<T>> {
    let r = a.rank();
    let (m, k, n) = (a.dims()[r - 2], a.dims()[r - 1], b.dims()[r - 1]);
    let batch: usize = a.dims()[..r - 2].iter().product();
    let (a_mat, a_t) = matrix_view(a)?;
    let (b_mat, b_t) = matrix_view(b)?;
    let (a_ld, b_ld) = (if a_t { m } else { k }, if b_t { k } else { n });
    let mut c = vec![T::ZERO; batch * m * n];
    with_slice::<T, _>(&a_mat, |a_all| {
        with_slice::<T, _>(&b_mat, |b_all| {
            c.par_chunks_mut((m * n).max(1))
                .enumerate()
                .for_each(|(i, c)| {
                    let a = Operand {
                        data: &a_all[i * m * k..(i + 1) * m * k],
                        transposed: a_t,
                        ld: a_ld,
                    };
                    let b = Operand {
                        data: &b_all[i * k * n..(i + 1) * k * n],
                        transposed: b_t,
                        ld: b_ld,
                    };
                    T::product((m, n, k), a, b, None, c);
                })
        })
    })??;
    Ok(c)
}

fn product_shape(a: &Tensor, b: &Tensor) -> Vec<usize> {
    let mut shape = a.dims().to_vec();
    let r = shape.len();
    shape[r - 1] = b.dims()[r - 1];
    shape
}

/// `a (…, m, k) · b (…, k, n)`: through MKL for bf16 ([`handles_bf16`]) and for f32 with more
/// than [`F32_MIN_ROWS`] rows when both have the same leading dimensions, else candle's
/// `matmul`.
pub fn matmul(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    fn product<T: Elem>(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
        Tensor::from_vec(batched::<T>(a, b)?, product_shape(a, b), &Device::Cpu)
    }
    match takes_product(a, b)? {
        Some(Precision::Bf16) => product::<bf16>(a, b),
        Some(Precision::F32) => product::<f32>(a, b),
        None => a.matmul(b),
    }
}

/// An additive f32 mask for [`attention_probs`]: rows of the score rows' length, `row_of(r)`
/// naming the row of `values` that score row `r` takes.
#[derive(Clone, Copy)]
pub struct RowMask<'a> {
    pub values: &'a Tensor,
    pub row_of: &'a (dyn Fn(usize) -> usize + Sync),
}

/// `softmax(q · kᵀ · scale + mask)` over the keys, in f32, stored in `q`'s dtype, as
/// transformers' eager attention computes it (scores in `q`'s dtype, scaled, softmax in f32,
/// cast back), with the softmax done in place on the product: one buffer instead of four (a
/// full-attention vision block's scores are hundreds of MB, each page-faulted anew). `None`
/// when MKL does not take the product ([`matmul`]); the caller then computes it with candle.
pub fn attention_probs(
    q: &Tensor,
    kt: &Tensor,
    scale: f64,
    mask: Option<RowMask>,
) -> candle_core::Result<Option<Tensor>> {
    fn probs<T: Elem>(
        q: &Tensor,
        kt: &Tensor,
        scale: f32,
        mask: Option<RowMask>,
    ) -> candle_core::Result<Tensor> {
        let shape = product_shape(q, kt);
        let cols = *shape.last().unwrap_or(&0);
        let mut c = batched::<T>(q, kt)?;
        match mask {
            Some(m) => with_slice::<f32, _>(&m.values.contiguous()?, |values| {
                softmax_rows(&mut c, cols, scale, Some((values, m.row_of)))
            })?,
            None => softmax_rows(&mut c, cols, scale, None),
        }
        Tensor::from_vec(c, shape, &Device::Cpu)
    }
    let scale = scale as f32;
    Ok(match takes_product(q, kt)? {
        Some(Precision::Bf16) => Some(probs::<bf16>(q, kt, scale, mask)?),
        Some(Precision::F32) => Some(probs::<f32>(q, kt, scale, mask)?),
        None => None,
    })
}

thread_local! {
    /// Each thread's f32 copy of the score row it is normalising.
    static ROW: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Mask rows and the mapping from score rows to them (see [`RowMask`]).
type MaskRows<'a> = (&'a [f32], &'a (dyn Fn(usize) -> usize + Sync));

fn softmax_rows<T: Elem>(c: &mut [T], cols: usize, scale: f32, mask: Option<MaskRows>) {
    c.par_chunks_mut(cols.max(1))
        .enumerate()
        .for_each(|(r, row)| {
            let mask = mask.map(|(values, row_of)| &values[row_of(r) * cols..][..cols]);
            ROW.with_borrow_mut(|x| softmax_row(row, scale, mask, x))
        });
}

fn softmax_row<T: Elem>(row: &mut [T], scale: f32, mask: Option<&[f32]>, x: &mut Vec<f32>) {
    x.clear();
    x.extend(row.iter().map(|&v| v.scaled(scale)));
    if let Some(mask) = mask {
        x.iter_mut().zip(mask).for_each(|(x, m)| *x += m);
    }
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        // Every key masked: candle's softmax gives NaN here too; the row is never read.
        row.iter_mut().for_each(|v| *v = T::store(f32::NAN));
        return;
    }
    let mut sum = 0f32;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for (o, v) in row.iter_mut().zip(x.iter()) {
        *o = T::store(v / sum);
    }
}

/// Whether [`linear`] takes `x` through MKL: bf16 ([`handles_bf16`]), or f32 with more than
/// [`F32_MIN_ROWS`] rows.
pub fn takes_linear(x: &Tensor, w: &Tensor) -> bool {
    let rows = x.elem_count() / x.dim(D::Minus1).unwrap_or(1).max(1);
    (handles_bf16(x) && w.dtype() == DType::BF16)
        || (handles_f32(x, rows) && w.dtype() == DType::F32)
}

/// `x (…, k) · wᵀ + bias` for a weight `w (n, k)`, through MKL (see [`takes_linear`]). In bf16
/// the bias is added in f32 before the one rounding, as PyTorch's fused `addmm` does.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Tensor> {
    let (n, k) = w.dims2()?;
    let mut shape = x.dims().to_vec();
    let last = shape.len() - 1;
    if shape[last] != k || x.dtype() != w.dtype() {
        candle_core::bail!(
            "linear layer of input size {k} ({:?}) got rows of {} ({:?})",
            w.dtype(),
            shape[last],
            x.dtype()
        );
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
    shape[last] = n;
    fn product<T: Elem>(
        x: &Tensor,
        w: &Tensor,
        (m, n, k): (usize, usize, usize),
        bias: Option<&[f32]>,
        shape: Vec<usize>,
    ) -> candle_core::Result<Tensor> {
        let mut c = vec![T::ZERO; m * n];
        with_slice::<T, _>(x, |xs| {
            with_slice::<T, _>(w, |ws| {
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
                T::product((m, n, k), a, b, bias, &mut c);
            })
        })??;
        Tensor::from_vec(c, shape, &Device::Cpu)
    }
    match x.dtype() {
        DType::BF16 => product::<bf16>(&x, &w, (m, n, k), bias.as_deref(), shape),
        _ => product::<f32>(&x, &w, (m, n, k), bias.as_deref(), shape),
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
    fn f32_products_match_candle_and_can_be_left_to_it() -> candle_core::Result<()> {
        if get().is_err() {
            assert!(
                std::env::var_os("LKALERT_REQUIRE_MKL").is_none(),
                "MKL was required: {}",
                get().err().unwrap_or_default()
            );
            return Ok(());
        }
        let dev = Device::Cpu;
        let f = |n: usize, shape: &[usize], seed| {
            let v: Vec<f32> = values(n, seed).iter().map(|v| v.to_f32()).collect();
            Tensor::from_vec(v, shape, &dev)
        };
        let x = f(40 * 70, &[2, 20, 70], 1)?;
        let w = f(130 * 70, &[130, 70], 2)?;
        let bias = f(130, &[130], 3)?;
        assert!(takes_linear(&x, &w));
        let ours = linear(&x, &w, Some(&bias))?;
        let theirs = x.broadcast_matmul(&w.t()?)?.broadcast_add(&bias)?;
        assert!(
            max_diff(&ours, &theirs) < 1e-4,
            "{}",
            max_diff(&ours, &theirs)
        );
        let q = f(3 * 20 * 16, &[3, 20, 16], 4)?;
        let k = f(3 * 9 * 16, &[3, 9, 16], 5)?;
        let ours = matmul(&q, &k.t()?)?;
        let theirs = q.matmul(&k.t()?)?;
        assert!(
            max_diff(&ours, &theirs) < 1e-5,
            "{}",
            max_diff(&ours, &theirs)
        );
        // An empty inner dimension: zeros plus the bias, in every column task.
        let mkl = get().unwrap();
        let (m, n) = (40, 1000);
        let no_values: [f32; 0] = [];
        let empty = Operand {
            data: &no_values,
            transposed: false,
            ld: 1,
        };
        let b_empty = Operand { ld: n, ..empty };
        let bias: Vec<f32> = (0..n).map(|j| j as f32).collect();
        let mut out = vec![f32::NAN; m * n];
        mkl.sgemm((m, n, 0), empty, b_empty, Some(&bias), &mut out);
        assert!(out.chunks(n).all(|row| row == bias.as_slice()));
        // Few rows (decoding) and products left to candle by request do not go to MKL.
        assert!(!takes_linear(&f(2 * 70, &[2, 70], 6)?, &w));
        assert!(!with_candle_products(|| takes_linear(&x, &w)));
        assert!(takes_linear(&x, &w));
        Ok(())
    }

    /// The unfused ops of transformers' eager attention, in f32 for both dtypes.
    fn unfused(q: &Tensor, kt: &Tensor, scale: f64, mask: Option<&Tensor>) -> Tensor {
        let scores = (q.matmul(kt).unwrap() * scale)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let scores = match mask {
            Some(m) => scores.broadcast_add(m).unwrap(),
            None => scores,
        };
        candle_nn::ops::softmax_last_dim(&scores).unwrap()
    }

    #[test]
    fn attention_probs_match_the_unfused_ops_in_both_dtypes() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let q32: Vec<f32> = values(2 * 3 * 12 * 16, 8)
            .iter()
            .map(|v| v.to_f32())
            .collect();
        let k32: Vec<f32> = values(2 * 3 * 37 * 16, 9)
            .iter()
            .map(|v| v.to_f32())
            .collect();
        let q32 = Tensor::from_vec(q32, (2, 3, 12, 16), &dev)?;
        let k32 = Tensor::from_vec(k32, (2, 3, 37, 16), &dev)?;
        // A mask per (batch, query row) broadcast over the heads.
        let mask: Vec<f32> = (0..2 * 12 * 37)
            .map(|i| if i % 5 == 0 { f32::NEG_INFINITY } else { 0.0 })
            .collect();
        let mask_t = Tensor::from_slice(&mask, (2, 1, 12, 37), &dev)?;
        let row_of = |r: usize| (r / (3 * 12)) * 12 + r % 12;
        let row_mask = RowMask {
            values: &mask_t,
            row_of: &row_of,
        };
        for (dtype, tolerance, available) in [
            (DType::F32, 1e-6, get().is_ok()),
            // A score's bf16 rounding may differ by one unit with the summation order (a few
            // per cent of its probability), then one rounding of values below 1 (2^-9).
            (DType::BF16, 1.0 / 128.0, bf16().is_ok()),
        ] {
            if !available {
                continue;
            }
            let (q, k) = (q32.to_dtype(dtype)?, k32.to_dtype(dtype)?);
            let kt = k.t()?;
            for (ours, theirs) in [
                (
                    attention_probs(&q, &kt, 0.37, None)?,
                    unfused(&q, &kt, 0.37, None),
                ),
                (
                    attention_probs(&q, &kt, 0.37, Some(row_mask))?,
                    unfused(&q, &kt, 0.37, Some(&mask_t)),
                ),
            ] {
                let ours = ours.expect("MKL takes these products");
                assert_eq!(ours.dtype(), dtype);
                let d = max_diff(&ours, &theirs);
                assert!(d <= tolerance, "{dtype:?}: {d}");
            }
        }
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
