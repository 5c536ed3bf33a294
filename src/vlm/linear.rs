//! The decoder's linear layers, with a matrix-vector path for decoding.
//!
//! A decoding step multiplies a handful of activation rows (one per batch row) by every weight
//! matrix of the decoder and by the LM head: 2.5 GB of f32 weights per step for a 3B-shaped
//! model, each used for only a few multiply-adds. That is memory-bound work, and a general GEMM
//! handles it badly: it packs (copies) the whole right-hand side before multiplying, so every
//! weight is read twice and written once per step. [`Linear`] keeps candle's GEMM for prompts
//! (many rows) and, on the CPU in f32, streams each weight row once through dot products against
//! all activation rows instead. Where MKL is loaded ([`super::mkl`]), f32 prompts go to its GEMM
//! instead of candle's. bf16 products go to [`super::bf16`] at every size (our matrix-vector
//! kernel for decoding; MKL's native GEMM or widened f32 tiles for prompts), the decoder's
//! weights packed once at load for MKL ([`super::packed`]) on CPUs with AMX; elsewhere bf16
//! weights are multiplied where they lie in the checkpoint's mapping ([`super::mapped`]).
//!
//! In f32, row `i` of the output depends only on row `i` of the input (the same dot products in the same
//! order whatever the batch), so a prompt decoded in a batch of up to [`GEMV_MAX_ROWS`] gets
//! bit-for-bit the tokens it gets alone (larger decoding batches start on the GEMM path).

use std::sync::Arc;

use anyhow::Result;
use candle_core::{DType, Device, Module, Tensor};

use super::kernels::{self, gemv_rows, with_cpu_f32};
use super::mapped::{MappedBf16, Matrix};
use super::packed::PackedBf16;
use super::products;

/// Up to this many activation rows, the CPU uses the matrix-vector path: past it the weights are
/// re-used enough that a blocked GEMM wins.
pub const GEMV_MAX_ROWS: usize = 8;

pub struct Linear {
    weight: Weight,
}

/// A layer's weight and bias: as loaded, in the checkpoint's mapping ([`MappedBf16`]), or
/// the weight packed for MKL's bf16 GEMM ([`PackedBf16`], which replaces the plain copy) with
/// the bias in f32.
enum Weight {
    Plain(candle_nn::Linear),
    InPlace {
        weight: Arc<MappedBf16>,
        bias: Option<Tensor>,
    },
    Packed {
        weight: PackedBf16,
        bias: Option<Vec<f32>>,
    },
}

impl Linear {
    /// A layer of `weight (n, k)`, kept as it is.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight: Weight::Plain(candle_nn::Linear::new(weight, bias)),
        }
    }

    /// A layer of the checkpoint's `weight (n, k)`, in place when it is mapped.
    pub fn from_matrix(weight: Matrix, bias: Option<Tensor>) -> Self {
        match weight {
            Matrix::Loaded(weight) => Self::new(weight, bias),
            Matrix::Mapped(weight) => Self {
                weight: Weight::InPlace { weight, bias },
            },
        }
    }

    /// A layer that decoding multiplies by a few rows at a time: a bf16 CPU weight is packed
    /// here, once, where MKL's packed bf16 GEMM will take its products ([`PackedBf16::pack`]);
    /// else as [`Self::from_matrix`]. (The vision tower's layers only ever see thousands of
    /// rows, for which the packing MKL does per call costs about 1 %, and their narrow inputs
    /// pad a packed copy up to 2.4×.)
    pub fn for_decoding(weight: Matrix, bias: Option<Tensor>) -> Result<Self> {
        let packed = match &weight {
            Matrix::Loaded(t) => PackedBf16::pack(t)?,
            Matrix::Mapped(m) => PackedBf16::pack_in_place(m)?,
        };
        let Some(packed) = packed else {
            return Ok(Self::from_matrix(weight, bias));
        };
        let bias = bias
            .map(|b| b.to_dtype(DType::F32)?.to_vec1::<f32>())
            .transpose()?;
        Ok(Self {
            weight: Weight::Packed {
                weight: packed,
                bias,
            },
        })
    }

    /// Whether `x` takes the matrix-vector path.
    fn uses_gemv(&self, x: &Tensor) -> bool {
        let Weight::Plain(inner) = &self.weight else {
            return false;
        };
        let rows = x.elem_count() / x.dim(candle_core::D::Minus1).unwrap_or(1).max(1);
        matches!(x.device(), Device::Cpu)
            && x.dtype() == DType::F32
            && inner.weight().dtype() == DType::F32
            && inner.weight().is_contiguous()
            && (1..=GEMV_MAX_ROWS).contains(&rows)
            && kernels::fast()
    }
}

fn forward_gemv(inner: &candle_nn::Linear, x: &Tensor) -> Result<Tensor> {
    let weight = inner.weight();
    let (n, k) = weight.dims2()?;
    let mut out_shape = x.dims().to_vec();
    let last = out_shape.len() - 1;
    if out_shape[last] != k {
        anyhow::bail!(
            "linear layer of input size {k} got rows of {}",
            out_shape[last]
        );
    }
    out_shape[last] = n;
    let xs = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    let m = xs.len() / k;
    let mut y = vec![0f32; m * n];
    with_cpu_f32(weight, |w| gemv_rows(w, n, k, &xs, m, &mut y))?;
    let mut out = Tensor::from_vec(y, out_shape, x.device())?;
    if let Some(bias) = inner.bias() {
        out = out.broadcast_add(bias)?;
    }
    Ok(out)
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let inner = match &self.weight {
            // Only MKL can multiply the packed layout; products left to candle on this thread
            // (`products::with_candle_products`) need a model loaded under that setting.
            Weight::Packed { weight, bias } => return weight.linear(x, bias.as_deref()),
            Weight::InPlace { weight, bias } => {
                return products::linear_in_place(x, weight, bias.as_ref())
            }
            Weight::Plain(inner) => inner,
        };
        if products::takes_linear(x, inner.weight()) {
            return products::linear(x, inner.weight(), inner.bias());
        }
        if self.uses_gemv(x) {
            return forward_gemv(inner, x).map_err(|e| candle_core::Error::Msg(format!("{e:#}")));
        }
        inner.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::vlm::kernels::test_values as values;

    #[test]
    fn gemv_path_matches_candle_matmul() -> Result<()> {
        let dev = Device::Cpu;
        // k not a multiple of the lane count, n not a multiple of the task size.
        let (n, k) = (131, 203);
        let w = Tensor::from_vec(values(n * k, 1), (n, k), &dev)?;
        let b = Tensor::from_vec(values(n, 2), n, &dev)?;
        let layer = Linear::new(w.clone(), Some(b.clone()));
        for m in [1, 3, GEMV_MAX_ROWS] {
            let x = Tensor::from_vec(values(m * k, 3 + m), (1, m, k), &dev)?;
            assert!(layer.uses_gemv(&x));
            let ours = layer.forward(&x)?;
            let reference = x.broadcast_matmul(&w.t()?)?.broadcast_add(&b)?;
            assert_eq!(ours.dims(), reference.dims());
            let diff = (ours - reference)?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_scalar::<f32>()?;
            assert!(diff < 1e-4, "m={m}: max diff {diff}");
        }
        Ok(())
    }

    #[test]
    fn a_row_gets_the_same_bits_in_any_batch() -> Result<()> {
        let dev = Device::Cpu;
        let (n, k) = (70, 300);
        let layer = Linear::new(Tensor::from_vec(values(n * k, 5), (n, k), &dev)?, None);
        let rows = values(4 * k, 6);
        let alone = layer.forward(&Tensor::from_slice(&rows[k..2 * k], (1, k), &dev)?)?;
        let batched = layer.forward(&Tensor::from_slice(&rows, (4, k), &dev)?)?;
        assert_eq!(alone.to_vec2::<f32>()?[0], batched.to_vec2::<f32>()?[1]);
        Ok(())
    }

    #[test]
    fn many_rows_take_the_gemm_path() -> Result<()> {
        let dev = Device::Cpu;
        let layer = Linear::new(Tensor::zeros((4, 8), DType::F32, &dev)?, None);
        let x = Tensor::zeros((GEMV_MAX_ROWS + 1, 8), DType::F32, &dev)?;
        assert!(!layer.uses_gemv(&x));
        assert_eq!(layer.forward(&x)?.dims(), &[GEMV_MAX_ROWS + 1, 4]);
        Ok(())
    }
}
