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
    let rescale: Vec<f32> = rows
        .iter()
        .flat_map(|r| cols.iter().map(move |c| full / (r * c) as f32))
        .collect();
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

/// One axis of TF1's legacy bilinear resize as an `[out, in]` matrix: `src = dst * in / out`,
/// `i0 = floor(src)`, `i1 = min(i0 + 1, in - 1)`, weights `1 - (src - i0)` and `src - i0`.
/// As a matrix the resize runs on the matmul kernels (CPU and GPU alike).
fn legacy_matrix(input: usize, output: usize, device: &Device) -> Result<Tensor> {
    let scale = input as f32 / output as f32;
    let mut m = vec![0f32; output * input];
    for o in 0..output {
        let src = o as f32 * scale;
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let w = src - i0 as f32;
        m[o * input + i0] += 1.0 - w;
        m[o * input + i1] += w;
    }
    Ok(Tensor::from_vec(m, (output, input), device)?)
}

/// `tf.image.resize_bilinear(x, [out_h, out_w])` with TF1 defaults (align_corners=False,
/// half_pixel_centers=False), on NCHW.
pub fn resize_bilinear_legacy(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let device = x.device();
    // Width first at the low height (cheap), then the rows.
    let along_w = legacy_matrix(w, out_w, device)?.t()?;
    let x = x
        .reshape((n * c * h, w))?
        .matmul(&along_w)?
        .reshape((n * c, h, out_w))?;
    let along_h = legacy_matrix(h, out_h, device)?;
    Ok(along_h
        .broadcast_matmul(&x)?
        .reshape((n, c, out_h, out_w))?)
}

/// A `SAME`-padded convolution without bias, `weight` OIHW, computed as one matrix product per
/// frame over explicit patches (`[k*k*C_in, H_out*W_out]`): on CPU this is several times faster
/// than candle's tiled convolution for these shapes.
pub struct SameConv {
    /// `[C_out, k*k*C_in]`, columns ordered (ky, kx, c_in) like the patches.
    matrix: Tensor,
    weight: Tensor,
    kernel: usize,
    stride: usize,
}

impl SameConv {
    pub fn new(weight: Tensor, stride: usize) -> Result<Self> {
        let (c_out, c_in, kernel, _) = weight.dims4()?;
        let matrix = weight
            .permute((0, 2, 3, 1))?
            .reshape((c_out, kernel * kernel * c_in))?
            .contiguous()?;
        Ok(Self {
            matrix,
            weight,
            kernel,
            stride,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.kernel == 1 && self.stride == 1 {
            return Ok(x.conv2d(&self.weight, 0, 1, 1, 1)?);
        }
        let (n, _, h, w) = x.dims4()?;
        let (out_h, out_w) = (h.div_ceil(self.stride), w.div_ceil(self.stride));
        let padded = pad_same(x, self.kernel, self.stride)?;
        let frames = (0..n)
            .map(|i| {
                let frame = padded.narrow(0, i, 1)?;
                let taps = (0..self.kernel * self.kernel)
                    .map(|t| {
                        strided_window(
                            &frame,
                            t / self.kernel,
                            t % self.kernel,
                            out_h,
                            out_w,
                            self.stride,
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                let patches = Tensor::cat(&taps, 1)?.reshape(((), out_h * out_w))?;
                Ok(self.matrix.matmul(&patches)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&frames, 0)?.reshape((n, (), out_h, out_w))?)
    }
}

/// The view of padded NCHW `x` read by kernel tap (ky, kx): positions `ky + stride * o`.
fn strided_window(
    x: &Tensor,
    ky: usize,
    kx: usize,
    out_h: usize,
    out_w: usize,
    stride: usize,
) -> Result<Tensor> {
    if stride == 1 {
        return Ok(x.narrow(2, ky, out_h)?.narrow(3, kx, out_w)?);
    }
    let (n, c, h, w) = x.dims4()?;
    // Pad to multiples of the stride, split each axis into (position, phase), pick the phase.
    let (hp, wp) = (h.div_ceil(stride) * stride, w.div_ceil(stride) * stride);
    let x = x
        .pad_with_zeros(2, 0, hp - h)?
        .pad_with_zeros(3, 0, wp - w)?;
    let x = x.reshape((n, c, hp / stride, stride, wp / stride, stride))?;
    let v = x.narrow(2, ky / stride, out_h)?.narrow(3, ky % stride, 1)?;
    let v = v.narrow(4, kx / stride, out_w)?.narrow(5, kx % stride, 1)?;
    Ok(v.squeeze(5)?.squeeze(3)?)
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
        Ok(Self {
            taps,
            expand,
            kernel,
            stride,
        })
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
                // A contiguous copy first: candle's element-wise kernels are far slower on
                // strided views than a block copy plus a contiguous multiply.
                let view = self.window(&rows, 3, kx, out_w)?.contiguous()?;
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
        let idx: Vec<u32> = (0..len)
            .map(|o| (offset + o * self.stride) as u32)
            .collect();
        Ok(x.index_select(&Tensor::new(idx, x.device())?, dim)?)
    }
}

/// Mean over H and W, keeping them (`reduce_mean(axis=[1, 2], keepdims=True)` in NHWC).
pub fn spatial_mean(x: &Tensor) -> Result<Tensor> {
    Ok(x.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)?)
}
