//! TensorFlow 1.x semantics that candle does not provide directly: `SAME` padding (the extra row
//! and column go bottom/right), average pooling that ignores padded cells, the legacy
//! `resize_bilinear` mapping (no half-pixel offset) and a depthwise convolution with a channel
//! multiplier that avoids candle's per-group loop.

use anyhow::Result;
use candle_core::{Device, Tensor, D};

/// TF `SAME` padding for one spatial dimension: (before, after).
pub fn same_padding(size: usize, kernel: usize, stride: usize) -> (usize, usize) {
    let out = size.div_ceil(stride);
    let total = ((out - 1) * stride + kernel).saturating_sub(size);
    (total / 2, total - total / 2)
}

/// Zero-pads H and W (dims 2, 3 of NCHW) as TF `SAME` does for this kernel and stride.
pub fn pad_same(x: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (top, bottom) = same_padding(h, kernel, stride);
    let (left, right) = same_padding(w, kernel, stride);
    let mut x = x.clone();
    if top + bottom > 0 {
        x = x.pad_with_zeros(2, top, bottom)?;
    }
    if left + right > 0 {
        x = x.pad_with_zeros(3, left, right)?;
    }
    Ok(x)
}

/// Max pooling with TF `SAME` padding. Zero padding equals TF's here because every input is
/// post-ReLU (non-negative).
pub fn max_pool_same_nonneg(x: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    Ok(pad_same(x, kernel, stride)?.max_pool2d_with_stride(kernel, stride)?)
}

/// Average pooling with TF `SAME` padding: padded cells are excluded from the divisor.
pub fn avg_pool_same(x: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let pooled = pad_same(x, kernel, stride)?.avg_pool2d_with_stride(kernel, stride)?;
    let rows = real_cells(h, kernel, stride);
    let cols = real_cells(w, kernel, stride);
    let full = (kernel * kernel) as f32;
    let rescale: Vec<f32> = rows.iter().flat_map(|r| cols.iter().map(move |c| full / (r * c) as f32)).collect();
    let rescale = Tensor::from_vec(rescale, (1, 1, rows.len(), cols.len()), x.device())?;
    Ok(pooled.broadcast_mul(&rescale)?)
}

/// For each output position, how many of the kernel's cells fall inside the input.
fn real_cells(size: usize, kernel: usize, stride: usize) -> Vec<usize> {
    let (before, _) = same_padding(size, kernel, stride);
    (0..size.div_ceil(stride))
        .map(|o| {
            let start = (o * stride) as isize - before as isize;
            let end = (start + kernel as isize).min(size as isize);
            (end - start.max(0)) as usize
        })
        .collect()
}

/// One axis of TF1's legacy bilinear resize: `src = dst * in / out`, `i0 = floor(src)`,
/// `i1 = min(i0 + 1, in - 1)`, weight `src - i0`.
struct LegacyAxis {
    lower: Tensor,
    upper: Tensor,
    weight: Vec<f32>,
}

impl LegacyAxis {
    fn new(input: usize, output: usize, device: &Device) -> Result<Self> {
        let scale = input as f32 / output as f32;
        let (mut lower, mut upper, mut weight) = (vec![], vec![], vec![]);
        for o in 0..output {
            let src = o as f32 * scale;
            let i0 = (src.floor() as usize).min(input - 1);
            lower.push(i0 as u32);
            upper.push((i0 + 1).min(input - 1) as u32);
            weight.push(src - i0 as f32);
        }
        Ok(Self {
            lower: Tensor::new(lower, device)?,
            upper: Tensor::new(upper, device)?,
            weight,
        })
    }

    /// Interpolates along `dim` with `weight` shaped to broadcast along that dim.
    fn apply(&self, x: &Tensor, dim: usize) -> Result<Tensor> {
        let lo = x.index_select(&self.lower, dim)?;
        let hi = x.index_select(&self.upper, dim)?;
        let mut shape = vec![1; x.rank()];
        shape[dim] = self.weight.len();
        let w = Tensor::from_slice(&self.weight, shape, x.device())?;
        // TF's order: lo + (hi - lo) * w.
        Ok((&lo + (hi - &lo)?.broadcast_mul(&w)?)?)
    }
}

/// `tf.image.resize_bilinear(x, [out_h, out_w])` with TF1 defaults (align_corners=False,
/// half_pixel_centers=False), on NCHW.
pub fn resize_bilinear_legacy(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    // Width first at the low height: TF interpolates x inside each row, then blends the rows.
    let x = LegacyAxis::new(w, out_w, x.device())?.apply(x, 3)?;
    LegacyAxis::new(h, out_h, x.device())?.apply(&x, 2)
}

/// `tf.nn.depthwise_conv2d` with `SAME` padding: output channel `c*m + j` is input channel `c`
/// filtered by `weight[c*m + j]`. Computed as a sum of shifted, per-channel-scaled views.
pub struct DepthwiseConv {
    taps: Vec<Tensor>,
    expand: Option<Tensor>,
    kernel: usize,
    stride: usize,
}

impl DepthwiseConv {
    /// `weight`: `[C*m, 1, k, k]`.
    pub fn new(weight: &Tensor, multiplier: usize, stride: usize) -> Result<Self> {
        let (cm, _, kernel, _) = weight.dims4()?;
        let flat = weight.reshape((cm, kernel * kernel))?;
        let taps = (0..kernel * kernel)
            .map(|t| Ok(flat.narrow(1, t, 1)?.reshape((1, cm, 1, 1))?))
            .collect::<Result<Vec<_>>>()?;
        let expand = if multiplier > 1 {
            let idx: Vec<u32> = (0..cm as u32).map(|o| o / multiplier as u32).collect();
            Some(Tensor::new(idx, weight.device())?)
        } else {
            None
        };
        Ok(Self { taps, expand, kernel, stride })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = match &self.expand {
            Some(idx) => x.index_select(idx, 1)?,
            None => x.clone(),
        };
        let (_, _, h, w) = x.dims4()?;
        let (out_h, out_w) = (h.div_ceil(self.stride), w.div_ceil(self.stride));
        let padded = pad_same(&x, self.kernel, self.stride)?;
        let mut acc: Option<Tensor> = None;
        for ky in 0..self.kernel {
            let rows = self.window(&padded, 2, ky, out_h)?;
            for kx in 0..self.kernel {
                let view = self.window(&rows, 3, kx, out_w)?;
                let term = view.broadcast_mul(&self.taps[ky * self.kernel + kx])?;
                acc = Some(match acc {
                    Some(a) => (a + term)?,
                    None => term,
                });
            }
        }
        Ok(acc.expect("kernel is at least 1x1"))
    }

    /// Positions `offset, offset + stride, …` (count `len`) along `dim`.
    fn window(&self, x: &Tensor, dim: usize, offset: usize, len: usize) -> Result<Tensor> {
        if self.stride == 1 {
            return Ok(x.narrow(dim, offset, len)?);
        }
        let idx: Vec<u32> = (0..len).map(|o| (offset + o * self.stride) as u32).collect();
        Ok(x.index_select(&Tensor::new(idx, x.device())?, dim)?)
    }
}

/// Mean over H and W, keeping them (`reduce_mean(axis=[1, 2], keepdims=True)` in NHWC).
pub fn spatial_mean(x: &Tensor) -> Result<Tensor> {
    Ok(x.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)?)
}
