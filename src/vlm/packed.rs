//! bf16 weights packed once, at load, into the layout of MKL's bf16 GEMM.
//!
//! MKL's bf16 GEMM copies its right-hand side into a blocked layout for its AVX512_BF16 / AMX
//! kernels before it multiplies. Handed a plain weight, it does so on every call, and a decoding
//! step, a few activation rows against every weight, is then dominated by that copy: each
//! weight is read twice and written once per step. Packed once (`cblas_gemm_bf16bf16f32_pack`),
//! the product streams the weight once (measured on one Sapphire Rapids core, 4 rows against an
//! 11008 × 2048 weight: 6.5 GB/s plain, 16–19 GB/s packed; 1190 rows: 13 % faster).
//!
//! The weight is packed in column slices, one per thread of the rayon pool it is loaded in (the
//! service loads in a pool of a worker's size), so a product splits over the worker's threads;
//! the layer then keeps only the packed copy. The packed layout is larger than the weight (MKL's
//! padding: measured 1.1–1.4× for slices of 5000 columns or more, 1.75× for 1024 × 2048, 6× for
//! 256 × 2048), so a slice is never narrower than [`MIN_COLUMNS`] (fewer slices than threads
//! where needed), and weights with fewer outputs stay plain.
//!
//! A packed product gives a row the same bits whatever the number of rows beside it (checked
//! in the tests for batches of 1 to 64 rows), so in bf16 a prompt decoded in a batch gets its own
//! logits, as in f32.

use std::alloc::Layout;
use std::ptr::NonNull;
use std::sync::atomic::{AtomicUsize, Ordering};

use candle_core::{DType, Device, Tensor};
use half::bf16;
use rayon::prelude::*;

use super::kernels::with_cpu_slice;
use super::mapped::MappedBf16;
use super::mkl::{self, int, PackedApi, B_MATRIX, NO_TRANS, PACKED, ROW_MAJOR, TRANS};
use super::products;
use super::tiles::{self, TILE_ROWS};

/// The narrowest column slice packed, and so the fewest outputs of a weight packed: narrower
/// slices' packed copies would be several times their size (MKL pads the packed layout to
/// blocks of its own) for little gain.
pub const MIN_COLUMNS: usize = 1024;

/// Weights packed in this process, and the bytes reserved for them (for the load's log).
static PACKED_WEIGHTS: AtomicUsize = AtomicUsize::new(0);
static PACKED_BYTES: AtomicUsize = AtomicUsize::new(0);

/// How many weights this process has packed so far, and the bytes reserved for them (MKL's
/// size estimate; what it writes is up to that).
pub fn packed_so_far() -> (usize, usize) {
    (
        PACKED_WEIGHTS.load(Ordering::Relaxed),
        PACKED_BYTES.load(Ordering::Relaxed),
    )
}

thread_local! {
    static PACK_EVERY_WEIGHT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every bf16 weight loaded on this thread packed where MKL's native bf16 GEMM
/// can be used, whatever its size and whether or not the CPU's plan packs weights, so that
/// small test checkpoints take the packed path too.
#[doc(hidden)]
pub fn with_every_weight_packed<R>(f: impl FnOnce() -> R) -> R {
    products::with_flag_set(&PACK_EVERY_WEIGHT, f)
}

/// A linear layer's weight `w (n, k)`, packed as the right-hand side `wᵀ` of MKL's bf16 GEMM.
pub struct PackedBf16 {
    n: usize,
    k: usize,
    /// Column slices (first column, columns): one per thread of the loading pool, none
    /// narrower than [`MIN_COLUMNS`].
    slices: Vec<(usize, usize)>,
    buffers: Vec<Buffer>,
    api: PackedApi,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedBf16")
            .field("n", &self.n)
            .field("k", &self.k)
            .field("slices", &self.slices)
            .finish()
    }
}

impl PackedBf16 {
    /// `weight (n, k)` packed, or `None` where its products would not go through MKL's packed
    /// bf16 GEMM: not a bf16 CPU tensor, no native bf16 here (or products left to candle on
    /// this thread), an MKL without the packed API, or fewer than [`MIN_COLUMNS`] outputs
    /// (unless [`with_every_weight_packed`]).
    pub fn pack(weight: &Tensor) -> candle_core::Result<Option<Self>> {
        if !products::handles_bf16(weight) || !Self::planned() {
            return Ok(None);
        }
        let (n, k) = weight.dims2()?;
        let weight = weight.contiguous()?;
        with_cpu_slice::<bf16, _>(&weight, |w| Self::pack_values(w, n, k))?
    }

    /// [`Self::pack`] of a weight in the checkpoint's mapping, read from there; the mapping's
    /// pages it made resident are released after (the layer keeps only the packed copy).
    pub fn pack_in_place(weight: &MappedBf16) -> candle_core::Result<Option<Self>> {
        if !products::takes_bf16_products() || !Self::planned() {
            return Ok(None);
        }
        let (n, k) = weight
            .dims2()
            .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        let packed = Self::pack_values(weight.values(), n, k)?;
        if packed.is_some() {
            weight.release_pages();
        }
        Ok(packed)
    }

    /// Packed only where the plan says so (CPUs with AMX; elsewhere our matrix-vector kernel
    /// streams plain weights faster), or everywhere on request.
    fn planned() -> bool {
        super::bf16::plan().is_ok_and(|p| p.packs_weights()) || PACK_EVERY_WEIGHT.get()
    }

    /// The row-major `w (n, k)` packed (see [`Self::pack`]).
    fn pack_values(w: &[bf16], n: usize, k: usize) -> candle_core::Result<Option<Self>> {
        let Some(api) = mkl::bf16().ok().and_then(|m| m.packed_bf16) else {
            return Ok(None);
        };
        if (n < MIN_COLUMNS && !PACK_EVERY_WEIGHT.get()) || n == 0 || k == 0 {
            return Ok(None);
        }
        if w.len() != n * k {
            candle_core::bail!("{} bf16 values for a {n} × {k} weight", w.len());
        }
        let slices = rayon::current_num_threads().min(n / MIN_COLUMNS).max(1);
        let per_slice = n.div_ceil(slices).next_multiple_of(64).min(n);
        let slices: Vec<(usize, usize)> = (0..n)
            .step_by(per_slice)
            .map(|c0| (c0, per_slice.min(n - c0)))
            .collect();
        let buffers = slices
            .par_iter()
            .map(|&(c0, cols)| {
                // SAFETY: MKL's documented signature; the returned size is in bytes.
                let size = unsafe { (api.size)(B_MATRIX, int(TILE_ROWS), int(cols), int(k)) };
                // Never less than the slice itself: an MKL that said so would write past
                // the buffer.
                if size < cols * k * std::mem::size_of::<bf16>() {
                    candle_core::bail!(
                        "MKL asked for {size} bytes to pack {cols} × {k} bf16 values"
                    );
                }
                let buffer = Buffer::zeroed(size)?;
                // SAFETY: rows c0..c0+cols of `w (n, k)` are in bounds (`wᵀ` from column
                // c0, ld = k); `buffer` holds the size MKL asked for.
                unsafe {
                    (api.pack)(
                        ROW_MAJOR,
                        B_MATRIX,
                        TRANS,
                        int(TILE_ROWS),
                        int(cols),
                        int(k),
                        w[c0 * k..].as_ptr().cast(),
                        int(k),
                        buffer.ptr.as_ptr().cast(),
                    )
                };
                Ok(buffer)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        PACKED_WEIGHTS.fetch_add(1, Ordering::Relaxed);
        let reserved: usize = buffers.iter().map(|b| b.layout.size()).sum();
        PACKED_BYTES.fetch_add(reserved, Ordering::Relaxed);
        Ok(Some(Self {
            n,
            k,
            slices,
            buffers,
            api,
        }))
    }

    /// Output features.
    pub fn out_features(&self) -> usize {
        self.n
    }

    /// Input features.
    pub fn in_features(&self) -> usize {
        self.k
    }

    /// `x (…, k) · wᵀ + bias`, accumulated in f32 and rounded once to bf16 (the bias added in
    /// f32 first, as PyTorch's fused `addmm`). `x` is a bf16 CPU tensor.
    pub fn linear(&self, x: &Tensor, bias: Option<&[f32]>) -> candle_core::Result<Tensor> {
        let (n, k) = (self.n, self.k);
        let mut shape = x.dims().to_vec();
        if shape.last() != Some(&k)
            || x.dtype() != DType::BF16
            || !matches!(x.device(), Device::Cpu)
        {
            candle_core::bail!(
                "a packed bf16 layer of input size {k} takes bf16 CPU rows of {k}, got {:?} {:?} on {:?}",
                x.dims(),
                x.dtype(),
                x.device().location()
            );
        }
        if bias.is_some_and(|b| b.len() != n) {
            candle_core::bail!("bias of the wrong length for {n} outputs");
        }
        let m = x.elem_count() / k;
        if let Some(last) = shape.last_mut() {
            *last = n;
        }
        let x = x.contiguous()?;
        let mut out = vec![bf16::ZERO; m * n];
        with_cpu_slice::<bf16, _>(&x, |xs| {
            tiles::bf16_tiles(
                (m, n, k),
                &self.slices,
                bias,
                &mut out,
                |t, r0, rows, tile| {
                    let cols = self.slices[t].1;
                    // SAFETY: rows r0..r0+rows of `xs (m, k)` are in bounds; the slice's buffer
                    // was packed for `cols` columns and depth k; `tile` holds rows × cols.
                    unsafe {
                        (self.api.compute)(
                            ROW_MAJOR,
                            NO_TRANS,
                            PACKED,
                            int(rows),
                            int(cols),
                            int(k),
                            1.0,
                            xs[r0 * k..].as_ptr().cast(),
                            int(k),
                            self.buffers[t].ptr.as_ptr().cast(),
                            int(k),
                            0.0,
                            tile.as_mut_ptr(),
                            int(cols),
                        )
                    }
                },
            )
        })?;
        Tensor::from_vec(out, shape, &Device::Cpu)
    }
}

/// Memory for one packed slice, 64-byte aligned (as MKL advises for packed operands) and
/// zeroed, so that any padding MKL's layout skips but its kernels read is defined. Through the
/// allocator's `calloc` path, which leaves memory fresh from the kernel (zero already)
/// untouched: the part of MKL's size estimate it never writes then need not become resident.
/// Memory reused from the heap is zeroed in full.
struct Buffer {
    base: NonNull<u8>,
    layout: Layout,
    ptr: NonNull<u8>,
}

// SAFETY: the buffer is written once, while packing, and only read afterwards.
unsafe impl Send for Buffer {}
unsafe impl Sync for Buffer {}

impl Buffer {
    const ALIGN: usize = 64;

    fn zeroed(size: usize) -> candle_core::Result<Self> {
        // Allocated with the allocator's own alignment and aligned by hand: a larger alignment
        // would make it zero every byte itself, faulting in the whole reservation.
        let layout = Layout::from_size_align(size.max(1) + Self::ALIGN, 16)
            .map_err(|e| candle_core::Error::Msg(format!("packed weight of {size} bytes: {e}")))?;
        // SAFETY: the layout's size is non-zero.
        let base = NonNull::new(unsafe { std::alloc::alloc_zeroed(layout) }).ok_or_else(|| {
            candle_core::Error::Msg(format!("out of memory packing a weight ({size} bytes)"))
        })?;
        let offset = base.as_ptr().align_offset(Self::ALIGN);
        // SAFETY: offset < ALIGN, and ALIGN extra bytes were allocated.
        let ptr = unsafe { NonNull::new_unchecked(base.as_ptr().add(offset)) };
        Ok(Self { base, layout, ptr })
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        // SAFETY: allocated in `zeroed` with this layout.
        unsafe { std::alloc::dealloc(self.base.as_ptr(), self.layout) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<bf16> {
        let values = crate::vlm::kernels::test_values(n, seed);
        values.into_iter().map(bf16::from_f32).collect()
    }

    /// Native bf16 with the packed API here; else `false` (skipped), or a failure where the CI
    /// required MKL on a CPU with bf16 instructions.
    fn packed_or_skip() -> bool {
        let why = match mkl::bf16() {
            Ok(m) if m.has_packed_bf16() => return true,
            Ok(_) => "this MKL has no packed bf16 GEMM",
            Err(why) => why,
        };
        assert!(
            std::env::var_os("LKALERT_REQUIRE_MKL").is_none() || !mkl::cpu_has_bf16(),
            "MKL was required: {why}"
        );
        eprintln!("skipped: {why}");
        false
    }

    #[test]
    fn packed_products_match_the_plain_ones_and_keep_a_row_s_bits_in_any_batch(
    ) -> candle_core::Result<()> {
        if !packed_or_skip() {
            return Ok(());
        }
        let dev = Device::Cpu;
        // Two slices where there are two threads; n not a multiple of the slice size, k not a
        // multiple of MKL's blocks.
        let (n, k) = (2 * MIN_COLUMNS + 77, 203);
        let w = Tensor::from_vec(values(n * k, 1), (n, k), &dev)?;
        let bias: Vec<f32> = values(n, 2).iter().map(|v| v.to_f32()).collect();
        let bias_t = Tensor::from_slice(&bias, n, &dev)?;
        // Packed whatever the plan (which packs only on CPUs with AMX): the path
        // LKALERT_BF16_KERNELS=mkl takes on any CPU with bf16 instructions.
        let packed = with_every_weight_packed(|| PackedBf16::pack(&w))?.expect("packed");
        assert_eq!((packed.out_features(), packed.in_features()), (n, k));
        let threads = rayon::current_num_threads();
        assert_eq!(
            packed.slices.len(),
            threads.clamp(1, 2),
            "{:?}",
            packed.slices
        );
        let rows = values(64 * k, 3);
        let mut alone = Vec::new();
        for m in [1, 2, 4, 8, 9, 16, 17, 32, 64] {
            let x = Tensor::from_slice(&rows[..m * k], (1, m, k), &dev)?;
            let ours = packed.linear(&x, Some(&bias))?;
            assert_eq!(ours.dims(), &[1, m, n]);
            // The f32 product of the same bf16 values, rounded once.
            let theirs = x
                .to_dtype(DType::F32)?
                .broadcast_matmul(&w.to_dtype(DType::F32)?.t()?)?
                .broadcast_add(&bias_t)?;
            // One bf16 rounding of the f32 sum (half a unit: 2^-9 relative) and the f32
            // summation order.
            let ours_f32 = ours.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let theirs = theirs.flatten_all()?.to_vec1::<f32>()?;
            for (i, (o, t)) in ours_f32.iter().zip(&theirs).enumerate() {
                assert!(
                    (o - t).abs() <= t.abs() / 256.0 + 1e-3,
                    "m={m}, element {i}: {o} against {t}"
                );
            }
            let first = ours.get(0)?.get(0)?.to_vec1::<bf16>()?;
            if m == 1 {
                alone = first;
            } else {
                assert_eq!(first, alone, "row 0 changed bits in a batch of {m}");
            }
        }
        Ok(())
    }

    #[test]
    fn what_mkl_would_not_take_is_not_packed() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let f32_weight = Tensor::zeros((MIN_COLUMNS, 8), DType::F32, &dev)?;
        assert!(PackedBf16::pack(&f32_weight)?.is_none());
        let narrow = Tensor::zeros((MIN_COLUMNS - 1, 8), DType::BF16, &dev)?;
        assert!(PackedBf16::pack(&narrow)?.is_none());
        let wide = Tensor::zeros((MIN_COLUMNS, 8), DType::BF16, &dev)?;
        assert!(products::with_candle_products(|| PackedBf16::pack(&wide))?.is_none());
        Ok(())
    }

    #[test]
    fn wrong_input_is_an_error() -> candle_core::Result<()> {
        if !packed_or_skip() {
            return Ok(());
        }
        let dev = Device::Cpu;
        let w = Tensor::from_vec(values(MIN_COLUMNS * 16, 4), (MIN_COLUMNS, 16), &dev)?;
        let packed = with_every_weight_packed(|| PackedBf16::pack(&w))?.expect("packed");
        let short = Tensor::zeros((2, 15), DType::BF16, &dev)?;
        assert!(packed.linear(&short, None).is_err());
        let f32_rows = Tensor::zeros((2, 16), DType::F32, &dev)?;
        assert!(packed.linear(&f32_rows, None).is_err());
        assert!(packed
            .linear(&Tensor::zeros((2, 16), DType::BF16, &dev)?, Some(&[0.0]))
            .is_err());
        Ok(())
    }
}
