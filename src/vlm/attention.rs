//! Attention of a decoding step on the CPU: each query head's single query against its KV
//! head's cached keys and values, read in place.
//!
//! Grouped-query attention shares one KV head among `heads / kv_heads` query heads; the matrix
//! form would repeat (copy) K and V per query head and pack them again inside the GEMM, every
//! step. Here each query head simply reads its group's slots of the cache.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;

use super::kernels::{axpy, dot, with_cpu_f32};

/// Whether [`decode`] handles queries on this device in this dtype (CPU, f32, hardware FMA).
pub fn handles(device: &Device, dtype: DType) -> bool {
    matches!(device, Device::Cpu) && dtype == DType::F32 && super::kernels::fast()
}

/// `q (B, heads, 1, hd)` against the first `total` slots of `keys`/`values`
/// `(B, kv_heads, capacity, hd)`; a key is visible when `key_valid[b][j]` or it is the query's
/// own slot (the last). Returns `(B, heads, 1, hd)`.
pub fn decode(
    q: &Tensor,
    keys: &Tensor,
    values: &Tensor,
    total: usize,
    key_valid: &[Vec<bool>],
    scale: f64,
) -> Result<Tensor> {
    let (b, heads, one, hd) = q.dims4()?;
    let (kb, kv_heads, capacity, khd) = keys.dims4()?;
    if one != 1 || kb != b || khd != hd || total > capacity || heads % kv_heads != 0 {
        bail!(
            "decode attention: q {:?} against cache {:?}",
            q.dims(),
            keys.dims()
        );
    }
    if key_valid.len() != b || key_valid.iter().any(|row| row.len() != total) {
        bail!("decode attention: key mask does not match {total} cached slots");
    }
    let group = heads / kv_heads;
    let q = q.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0f32; b * heads * hd];
    with_cpu_f32(keys, |k| {
        with_cpu_f32(values, |v| {
            out.par_chunks_mut(hd).enumerate().for_each(|(task, out)| {
                let (row, head) = (task / heads, task % heads);
                let base = (row * kv_heads + head / group) * capacity * hd;
                let query = &q[task * hd..(task + 1) * hd];
                attend(
                    query,
                    &k[base..base + total * hd],
                    &v[base..base + total * hd],
                    &key_valid[row],
                    scale as f32,
                    out,
                );
            })
        })
    })??;
    Ok(Tensor::from_vec(out, (b, heads, 1, hd), &Device::Cpu)?)
}

/// softmax(q·Kᵀ · scale) · V over the visible slots, written to `out`.
fn attend(q: &[f32], k: &[f32], v: &[f32], valid: &[bool], scale: f32, out: &mut [f32]) {
    let hd = q.len();
    let last = valid.len() - 1;
    let visible = |j: usize| valid[j] || j == last;
    let scores: Vec<f32> = (0..valid.len())
        .map(|j| {
            if visible(j) {
                dot(q, &k[j * hd..(j + 1) * hd]) * scale
            } else {
                f32::NEG_INFINITY
            }
        })
        .collect();
    let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f32> = scores.iter().map(|&s| (s - max).exp()).collect();
    let sum: f32 = weights.iter().sum();
    out.fill(0.0);
    for (j, &w) in weights.iter().enumerate() {
        if w != 0.0 {
            axpy(w / sum, &v[j * hd..(j + 1) * hd], out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::vlm::kernels::test_values as values;

    /// The matrix form with K/V repeated per query head, as transformers computes it.
    fn reference(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        valid: &[Vec<bool>],
        scale: f64,
    ) -> Result<Tensor> {
        let (_, heads, _, _) = q.dims4()?;
        let group = heads / k.dim(1)?;
        let k = candle_transformers::utils::repeat_kv(k.clone(), group)?.contiguous()?;
        let v = candle_transformers::utils::repeat_kv(v.clone(), group)?.contiguous()?;
        let total = k.dim(2)?;
        let mask: Vec<f32> = valid
            .iter()
            .flat_map(|row| {
                row.iter().enumerate().map(move |(j, &ok)| {
                    if ok || j == total - 1 {
                        0.0
                    } else {
                        f32::NEG_INFINITY
                    }
                })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (valid.len(), 1, 1, total), &Device::Cpu)?;
        let scores = (q.matmul(&k.t()?)? * scale)?.broadcast_add(&mask)?;
        Ok(candle_nn::ops::softmax_last_dim(&scores)?.matmul(&v)?)
    }

    #[test]
    fn matches_repeated_kv_attention_with_padding() -> Result<()> {
        let dev = Device::Cpu;
        let (b, heads, kv_heads, hd, total, capacity) = (2, 8, 2, 40, 23, 30);
        let q = Tensor::from_vec(values(b * heads * hd, 1), (b, heads, 1, hd), &dev)?;
        let k_all = Tensor::from_vec(
            values(b * kv_heads * capacity * hd, 2),
            (b, kv_heads, capacity, hd),
            &dev,
        )?;
        let v_all = Tensor::from_vec(
            values(b * kv_heads * capacity * hd, 3),
            (b, kv_heads, capacity, hd),
            &dev,
        )?;
        // Row 1 is left-padded by 5 slots.
        let valid = vec![vec![true; total], (0..total).map(|j| j >= 5).collect()];
        let ours = decode(&q, &k_all, &v_all, total, &valid, 0.37)?;
        let k = k_all.narrow(2, 0, total)?.contiguous()?;
        let v = v_all.narrow(2, 0, total)?.contiguous()?;
        let expected = reference(&q, &k, &v, &valid, 0.37)?;
        let diff = (ours - expected)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        assert!(diff < 1e-5, "max diff {diff}");
        Ok(())
    }

    #[test]
    fn refuses_a_mask_of_the_wrong_length() -> Result<()> {
        let dev = Device::Cpu;
        let q = Tensor::zeros((1, 2, 1, 4), DType::F32, &dev)?;
        let kv = Tensor::zeros((1, 1, 8, 4), DType::F32, &dev)?;
        assert!(decode(&q, &kv, &kv, 3, &[vec![true; 2]], 1.0).is_err());
        Ok(())
    }
}
