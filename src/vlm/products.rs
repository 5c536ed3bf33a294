//! Matrix products of the model's tensors on the CPU: the seam between candle tensors and the
//! kernels that multiply them. A product of bf16 CPU tensors goes to [`super::bf16`] (MKL's
//! native GEMM or our own kernels, as its plan says); an f32 product with more than
//! [`F32_MIN_ROWS`] rows goes to MKL's GEMM where MKL loads ([`super::mkl`]); everything else
//! is candle's own `matmul`. Attention's scores and softmax are fused here too
//! ([`attention_probs`]).

use candle_core::{DType, Device, Tensor, D};
use half::bf16;
use rayon::prelude::*;

use super::kernels::with_cpu_slice as with_slice;
use super::mkl::get;
use super::tiles::{round_bf16, widen_bf16, Operand};

/// Products with more rows than this go to MKL in f32; fewer stay on candle (attention of short
/// prompts) or the decoding kernels.
pub const F32_MIN_ROWS: usize = 8;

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
pub(crate) fn with_flag_set<R>(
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

fn enabled_here() -> bool {
    !CANDLE_ONLY.get()
}

/// Whether bf16 products of `t` are made here rather than by candle: a bf16 CPU tensor, on a
/// CPU where [`super::bf16::plan`] has kernels for them (MKL's native ones or our own).
pub fn handles_bf16(t: &Tensor) -> bool {
    t.dtype() == DType::BF16 && matches!(t.device(), Device::Cpu) && takes_bf16_products()
}

/// Whether bf16 products are made here on this thread (see [`handles_bf16`]).
pub fn takes_bf16_products() -> bool {
    enabled_here() && super::bf16::plan().is_ok()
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
    #[inline(always)]
    fn scaled(self, scale: f32) -> f32 {
        widen_bf16(round_bf16(widen_bf16(self) * scale))
    }
    #[inline(always)]
    fn store(v: f32) -> Self {
        round_bf16(v)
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
    // In lanes, so that it vectorises (the maximum of the same values, in any order).
    let mut lanes = [f32::NEG_INFINITY; 16];
    for chunk in x.chunks(16) {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l = l.max(v);
        }
    }
    let max = lanes.into_iter().fold(f32::NEG_INFINITY, f32::max);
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
    if x.dtype() != w.dtype() {
        candle_core::bail!(
            "linear layer of {:?} weights got {:?} rows",
            w.dtype(),
            x.dtype()
        );
    }
    let w = w.contiguous()?;
    match x.dtype() {
        DType::BF16 => with_slice::<bf16, _>(&w, |ws| linear_by(x, ws, (n, k), bias))?,
        _ => with_slice::<f32, _>(&w, |ws| linear_by(x, ws, (n, k), bias))?,
    }
}

/// [`linear`] by a bf16 weight used where it lies in the checkpoint ([`super::mapped`]): always
/// our bf16 kernels, whatever the thread's setting (candle cannot read the mapping).
pub fn linear_in_place(
    x: &Tensor,
    w: &super::mapped::MappedBf16,
    bias: Option<&Tensor>,
) -> candle_core::Result<Tensor> {
    let dims = w
        .dims2()
        .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
    if x.dtype() != DType::BF16 || !matches!(x.device(), Device::Cpu) {
        candle_core::bail!(
            "a linear layer of bf16 weights in place got {:?} rows on {:?}",
            x.dtype(),
            x.device()
        );
    }
    linear_by(x, w.values(), dims, bias)
}

/// `x (…, k) · wᵀ + bias` for the row-major `w (n, k)` of `x`'s element type.
fn linear_by<T: Elem>(
    x: &Tensor,
    ws: &[T],
    (n, k): (usize, usize),
    bias: Option<&Tensor>,
) -> candle_core::Result<Tensor> {
    let mut shape = x.dims().to_vec();
    let last = shape.len() - 1;
    if shape[last] != k {
        candle_core::bail!("linear layer of input size {k} got rows of {}", shape[last]);
    }
    let m = x.elem_count() / k.max(1);
    let x = x.contiguous()?;
    let bias = bias
        .map(|b| b.to_dtype(DType::F32)?.to_vec1::<f32>())
        .transpose()?;
    if bias.as_ref().is_some_and(|b| b.len() != n) {
        candle_core::bail!("bias of the wrong length for {n} outputs");
    }
    shape[last] = n;
    let mut c = vec![T::ZERO; m * n];
    with_slice::<T, _>(&x, |xs| {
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
        T::product((m, n, k), a, b, bias.as_deref(), &mut c);
    })?;
    Tensor::from_vec(c, shape, &Device::Cpu)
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

    use crate::vlm::tiles::test_support::bf16_values as values;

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
            (DType::BF16, 1.0 / 128.0, crate::vlm::bf16::plan().is_ok()),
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
        if crate::vlm::bf16::plan().is_err() {
            // No bf16 kernels at all (no AVX2+FMA, no bf16 instructions): nothing to check.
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
