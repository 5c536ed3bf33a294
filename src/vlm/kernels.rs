//! CPU kernels of the decoding step, all memory-bound: matrix-vector products over the
//! weights, and attention of one query against the cache. They are plain loops written so that
//! the compiler vectorises them, compiled for AVX-512 and AVX2 and picked at run time; every
//! copy sums in the same order, so results do not depend on the CPU or the batch.

use crate::simd::wide;
use anyhow::Result;
use candle_core::{Storage, Tensor};
use rayon::prelude::*;

/// Output rows per parallel task: enough work to amortise the task, small enough to balance.
const ROWS_PER_TASK: usize = 64;

/// Runs `f` on the contiguous values of a CPU tensor, without copying them.
pub fn with_cpu_slice<T: candle_core::WithDType, R>(
    t: &Tensor,
    f: impl FnOnce(&[T]) -> R,
) -> candle_core::Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("not a CPU tensor");
    };
    let all = cpu.as_slice::<T>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(f(&all[start..end])),
        None => candle_core::bail!("tensor is not contiguous"),
    }
}

/// [`with_cpu_slice`] for f32.
pub fn with_cpu_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    Ok(with_cpu_slice(t, f)?)
}

/// `y (m, n) = x (m, k) · wᵀ` for a row-major `w (n, k)`, each weight row read once.
pub fn gemv_rows(w: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    // Output laid out (n, m) per task so that each task owns a contiguous slice, then
    // transposed back: m is at most GEMV_MAX_ROWS, so the transpose is cheap.
    let mut by_col = vec![0f32; n * m];
    by_col
        .par_chunks_mut(ROWS_PER_TASK * m)
        .enumerate()
        .for_each(|(task, out)| {
            let first = task * ROWS_PER_TASK;
            for (r, out_row) in out.chunks_mut(m).enumerate() {
                let w_row = &w[(first + r) * k..(first + r + 1) * k];
                for (i, o) in out_row.iter_mut().enumerate() {
                    *o = dot(w_row, &x[i * k..(i + 1) * k]);
                }
            }
        });
    for (j, col) in by_col.chunks(m).enumerate() {
        for (i, &v) in col.iter().enumerate() {
            y[i * n + j] = v;
        }
    }
}

/// Lanes of the partial sums: four 16-wide accumulators keep an AVX-512 FMA pipeline full.
const LANES: usize = 64;

/// Whether the matrix-vector kernels run at full speed here: with fused multiply-add in
/// hardware (on x86, AVX2+FMA; elsewhere assumed, as on aarch64). Without it `mul_add` is a
/// library call per element, and candle's GEMM is the better path.
pub fn fast() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        true
    }
}

/// A dot product with a fixed summation order (on every CPU the same result): 64 strided
/// partial sums, combined pairwise, then the tail.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    wide(
        #[inline(always)]
        || dot_portable(a, b),
    )
}

/// Written so that the compiler vectorises it: the `LANES` accumulators are independent.
/// `mul_add` is a fused multiply-add on every target, so the result does not depend on which
/// copy runs.
#[inline(always)]
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = a.len() / LANES;
    for c in 0..chunks {
        let (ac, bc) = (&a[c * LANES..][..LANES], &b[c * LANES..][..LANES]);
        for l in 0..LANES {
            acc[l] = ac[l].mul_add(bc[l], acc[l]);
        }
    }
    let mut sum = combine_pairwise(&mut acc);
    for i in chunks * LANES..a.len() {
        sum = a[i].mul_add(b[i], sum);
    }
    sum
}

/// The sum of `acc` (a power-of-two number of partial sums), halving it pairwise: lane `l`
/// takes lane `l + width/2`, until one is left. Every kernel that promises the same bits on
/// every CPU combines its lanes this way.
#[inline(always)]
pub fn combine_pairwise(acc: &mut [f32]) -> f32 {
    let mut width = acc.len();
    debug_assert!(width.is_power_of_two());
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
}

/// `y += a · x`.
pub fn axpy(a: f32, x: &[f32], y: &mut [f32]) {
    wide(
        #[inline(always)]
        || axpy_portable(a, x, y),
    )
}

#[inline(always)]
fn axpy_portable(a: f32, x: &[f32], y: &mut [f32]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y = a.mul_add(x, *y);
    }
}

/// Deterministic values in [-1, 1) for the kernels' tests, varied by `seed`.
#[cfg(test)]
pub fn test_values(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 2654435761 + seed * 131) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_and_axpy_match_plain_sums() {
        for n in [0, 1, 63, 64, 65, 200] {
            let a: Vec<f32> = (0..n).map(|i| (i % 7) as f32 - 3.0).collect();
            let b: Vec<f32> = (0..n).map(|i| (i % 5) as f32 * 0.5).collect();
            let plain: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert_eq!(dot(&a, &b), plain, "n={n}");
            let mut y = b.clone();
            axpy(2.0, &a, &mut y);
            let expect: Vec<f32> = a.iter().zip(&b).map(|(x, y)| 2.0 * x + y).collect();
            assert_eq!(y, expect);
        }
    }
}
