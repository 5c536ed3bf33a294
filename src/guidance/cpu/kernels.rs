//! NHWC f32 kernels with TensorFlow 1.x semantics: `SAME` convolutions (the extra row and column
//! go bottom/right), depthwise convolutions with a channel multiplier, pooling that ignores
//! padded cells, and the legacy `resize_bilinear` mapping (no half-pixel offset).
//!
//! Why NHWC and not candle's NCHW: the channels of one pixel are contiguous, so a convolution's
//! patch rows are block copies, a 1x1 convolution is one GEMM over the activation as it lies,
//! and per-channel loops (depthwise, bias, pooling) run along contiguous memory.
//!
//! Work is split over output rows with rayon (the caller's pool), and every GEMM runs
//! single-threaded on its share, so its operands stay in that core's cache.

use rayon::prelude::*;

use super::winograd::Winograd;
use crate::guidance::ops::same_padding;
use crate::simd::wide;

/// An NHWC activation.
#[derive(Debug, Clone, PartialEq)]
pub struct Act {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl Act {
    pub fn zeros(n: usize, h: usize, w: usize, c: usize) -> Self {
        Self {
            n,
            h,
            w,
            c,
            data: vec![0.0; n * h * w * c],
        }
    }

    pub fn from_data(n: usize, h: usize, w: usize, c: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), n * h * w * c, "NHWC buffer of the wrong size");
        Self { n, h, w, c, data }
    }

    /// The channels of pixel (frame, y, x).
    #[inline(always)]
    fn pixel(&self, frame: usize, y: usize, x: usize) -> &[f32] {
        let at = ((frame * self.h + y) * self.w + x) * self.c;
        &self.data[at..at + self.c]
    }

    /// Same shape and a function of the elements of `self` and `other`.
    pub fn zip_map(mut self, other: &Act, f: impl Fn(f32, f32) -> f32 + Sync) -> Act {
        assert_eq!(
            (self.n, self.h, self.w, self.c),
            (other.n, other.h, other.w, other.c)
        );
        self.data
            .par_chunks_mut(PARALLEL_CHUNK)
            .zip(other.data.par_chunks(PARALLEL_CHUNK))
            .for_each(|(a, b)| {
                wide(
                    #[inline(always)]
                    || a.iter_mut().zip(b).for_each(|(a, &b)| *a = f(*a, b)),
                )
            });
        self
    }

    pub fn map(mut self, f: impl Fn(f32) -> f32 + Sync) -> Act {
        self.data.par_chunks_mut(PARALLEL_CHUNK).for_each(|a| {
            wide(
                #[inline(always)]
                || a.iter_mut().for_each(|v| *v = f(*v)),
            )
        });
        self
    }
}

/// Elements per parallel task of the element-wise maps.
const PARALLEL_CHUNK: usize = 1 << 14;

/// Patch floats a convolution task gathers before its GEMM: about 1 MiB, well inside a core's
/// L2, so the patches are still in cache when the GEMM reads them.
pub(super) const PATCH_BUDGET: usize = 1 << 18;

/// Output rows per task of one frame: at most `budget_rows`, and at least eight tasks per frame
/// for balance. It depends on neither the batch nor the thread count, and tasks never straddle
/// frames: gemm's blocking depends on a product's size, so a frame's outputs are then the same
/// bits whatever it is batched with and however many threads run it.
pub(super) fn rows_per_task(frame_rows: usize, budget_rows: usize) -> usize {
    budget_rows.clamp(1, frame_rows.div_ceil(8).max(1))
}

/// 1x1 convolutions over at most this many input channels run in f64: they are cheap, yet
/// they are where f32 rounding moved our outputs furthest from TensorFlow's (measured on the
/// parity fixture: f64 there brings the largest logit/embedding difference from 7.3e-5/1.06e-4
/// down to 4.7e-5/6.5e-5; f64 in the 3x3 convolutions does not help).
const F64_MAX_POINTWISE: usize = 128;

/// `dst = lhs · rhs`, all row-major and contiguous: `[m, k] · [k, n]`, on this thread (what
/// `dst` held is neither read nor kept).
pub(super) fn matmul<T: 'static + Copy + From<f32>>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    lhs: &[T],
    rhs: &[T],
) {
    assert!(dst.len() >= m * n && lhs.len() >= m * k && rhs.len() >= k * n);
    // SAFETY: the asserts above keep every access the strides describe inside the slices, and
    // `dst` is borrowed mutably, so it aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            1,
            n as isize,
            T::from(0.0),
            T::from(1.0),
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// A `SAME`-padded convolution, then a per-output-channel affine (an inference-time batch norm)
/// and an optional ReLU, applied to each task's GEMM output while it is still in cache. (The
/// affine is not folded into the weights: on the parity fixture that moved the outputs
/// further from TensorFlow's, which applies it after the convolution.)
#[derive(Debug, Clone)]
pub struct Conv {
    kernel: usize,
    stride: usize,
    c_in: usize,
    c_out: usize,
    /// `[k*k*c_in, c_out]`, rows ordered (ky, kx, c_in) like the patches.
    weight: Vec<f32>,
    /// The same in f64, for a 1x1 convolution of at most [`F64_MAX_POINTWISE`] inputs.
    weight_f64: Option<Vec<f64>>,
    /// The same transformed for Winograd's F(2x2, 3x3), for a 3x3 stride-1 convolution.
    winograd: Option<Winograd>,
    /// The affine after the convolution, applied to the GEMM's output while it is in cache.
    scale: Vec<f32>,
    bias: Vec<f32>,
    relu: bool,
}

/// `y = x * scale + shift` per channel.
#[derive(Debug, Clone)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl Affine {
    /// In place, on NHWC data with `scale.len()` channels.
    pub fn apply(&self, x: &mut Act) {
        assert_eq!(x.c, self.scale.len());
        for px in x.data.chunks_exact_mut(x.c) {
            for ((v, s), t) in px.iter_mut().zip(&self.scale).zip(&self.shift) {
                *v = *v * s + t;
            }
        }
    }
}

impl Conv {
    /// `oihw`: the weight as TF/candle order `[c_out, c_in, k, k]`; `affine` the batch norm that
    /// follows it, if any.
    pub fn new(
        oihw: &[f32],
        dims: [usize; 4],
        stride: usize,
        affine: Option<&Affine>,
        relu: bool,
    ) -> Self {
        let [c_out, c_in, kernel, kw] = dims;
        assert_eq!(kernel, kw, "square kernels only");
        assert_eq!(oihw.len(), c_out * c_in * kernel * kernel);
        let (scale, bias) = match affine {
            Some(a) => (a.scale.clone(), a.shift.clone()),
            None => (vec![1.0; c_out], vec![0.0; c_out]),
        };
        let kk = kernel * kernel;
        let mut weight = vec![0.0; kk * c_in * c_out];
        for o in 0..c_out {
            for c in 0..c_in {
                for t in 0..kk {
                    weight[(t * c_in + c) * c_out + o] = oihw[(o * c_in + c) * kk + t];
                }
            }
        }
        let weight_f64 = (kernel == 1 && c_in <= F64_MAX_POINTWISE)
            .then(|| weight.iter().map(|&v| f64::from(v)).collect());
        let winograd = (kernel == 3 && stride == 1).then(|| Winograd::new(&weight, c_in, c_out));
        Self {
            kernel,
            stride,
            c_in,
            c_out,
            weight,
            weight_f64,
            winograd,
            scale,
            bias,
            relu,
        }
    }

    pub fn c_out(&self) -> usize {
        self.c_out
    }

    pub fn forward(&self, x: &Act) -> Act {
        assert_eq!(x.c, self.c_in, "convolution input channels");
        let (k, s) = (self.kernel, self.stride);
        let (oh, ow) = (x.h.div_ceil(s), x.w.div_ceil(s));
        let mut out = Act::zeros(x.n, oh, ow, self.c_out);
        if let Some(winograd) = &self.winograd {
            winograd.forward(x, &mut out, |px| self.finish(px));
            return out;
        }
        let kkc = k * k * self.c_in;
        let pointwise = k == 1 && s == 1;
        let row_len = ow * self.c_out;
        let rows = rows_per_task(oh, PATCH_BUDGET / (ow * kkc).max(1));
        // (first output row, its block of the output), frame by frame.
        let mut tasks: Vec<(usize, &mut [f32])> = Vec::new();
        for (frame, block) in out.data.chunks_mut(oh * row_len).enumerate() {
            for (b, dst) in block.chunks_mut(rows * row_len).enumerate() {
                tasks.push((frame * oh + b * rows, dst));
            }
        }
        tasks.into_par_iter().for_each(|(first, dst)| {
            wide(
                #[inline(always)]
                || {
                    // The thread's own buffers, kept across calls: a fresh megabyte per task
                    // would cost page faults on every forward pass. Taken out and put back,
                    // not borrowed through a closure, so the loops stay inlined in `wide`.
                    let mut taken = SCRATCH.take();
                    let scratch = &mut taken;
                    let count = dst.len() / row_len;
                    let m = count * ow;
                    let patches = &mut scratch.patches;
                    let lhs: &[f32] = if pointwise {
                        // Output row r reads input row r: the rows are one contiguous block.
                        &x.data[first * ow * kkc..(first + count) * ow * kkc]
                    } else {
                        patches.resize(m * kkc, 0.0);
                        for r in 0..count {
                            self.gather_row(x, first + r, oh, ow, &mut patches[r * ow * kkc..]);
                        }
                        patches
                    };
                    if let Some(weight) = &self.weight_f64 {
                        scratch.lhs.clear();
                        scratch
                            .lhs
                            .extend(lhs[..m * kkc].iter().map(|&v| f64::from(v)));
                        scratch.dst.resize(m * self.c_out, 0.0);
                        matmul(m, self.c_out, kkc, &mut scratch.dst, &scratch.lhs, weight);
                        dst.iter_mut()
                            .zip(&scratch.dst)
                            .for_each(|(d, &v)| *d = v as f32);
                    } else {
                        matmul(m, self.c_out, kkc, dst, lhs, &self.weight);
                    }
                    dst.chunks_exact_mut(self.c_out)
                        .for_each(|px| self.finish(px));
                    SCRATCH.set(taken);
                },
            )
        });
        out
    }

    /// The affine and the ReLU, on one output pixel's channels.
    #[inline(always)]
    fn finish(&self, px: &mut [f32]) {
        let floor = if self.relu { 0.0 } else { f32::NEG_INFINITY };
        for ((v, s), b) in px.iter_mut().zip(&self.scale).zip(&self.bias) {
            *v = (*v * s + b).max(floor);
        }
    }

    /// The patches of output row `row` (frame-major over all frames): one `k*k*c_in` row per
    /// output pixel, zeros where the window leaves the input.
    #[inline(always)]
    fn gather_row(&self, x: &Act, row: usize, oh: usize, ow: usize, dst: &mut [f32]) {
        let (k, s, c) = (self.kernel, self.stride, self.c_in);
        let (frame, oy) = (row / oh, row % oh);
        let (top, _) = same_padding(x.h, k, s);
        let (left, _) = same_padding(x.w, k, s);
        let kkc = k * k * c;
        for ox in 0..ow {
            let patch = &mut dst[ox * kkc..(ox + 1) * kkc];
            let x0 = (ox * s) as isize - left as isize;
            for ky in 0..k {
                let span = &mut patch[ky * k * c..(ky + 1) * k * c];
                let iy = (oy * s + ky) as isize - top as isize;
                if iy < 0 || iy >= x.h as isize {
                    span.fill(0.0);
                    continue;
                }
                copy_row_span(x, frame, iy as usize, x0, k, span);
            }
        }
    }
}

/// Pixels `x0 .. x0 + n` of row `y` of `frame` into `dst` (`n * c` floats), zeros for those
/// left or right of the frame: one row of a convolution's window.
#[inline(always)]
pub(super) fn copy_row_span(x: &Act, frame: usize, y: usize, x0: isize, n: usize, dst: &mut [f32]) {
    let c = x.c;
    let row_at = (frame * x.h + y) * x.w;
    if x0 >= 0 && x0 as usize + n <= x.w {
        // The span's pixels are adjacent in NHWC: one copy.
        let at = (row_at + x0 as usize) * c;
        dst.copy_from_slice(&x.data[at..at + n * c]);
        return;
    }
    for (j, tap) in dst.chunks_exact_mut(c).enumerate() {
        let ix = x0 + j as isize;
        if ix < 0 || ix >= x.w as isize {
            tap.fill(0.0);
        } else {
            let at = (row_at + ix as usize) * c;
            tap.copy_from_slice(&x.data[at..at + c]);
        }
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Per-thread buffers of a convolution task, reused across its tasks.
#[derive(Default)]
struct Scratch {
    patches: Vec<f32>,
    lhs: Vec<f64>,
    dst: Vec<f64>,
}

/// `tf.nn.depthwise_conv2d` (3x3 or any square kernel, `SAME`): output channel `c*m + j` is
/// input channel `c` filtered by its own kernel; the batch norm that follows is folded in.
#[derive(Debug, Clone)]
pub struct Depthwise {
    kernel: usize,
    stride: usize,
    c_in: usize,
    multiplier: usize,
    /// `[k*k, c_in*m]`: per tap, one weight per output channel.
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Depthwise {
    /// `weight`: `[c_in*m, 1, k, k]` as TF/candle store it.
    pub fn new(
        weight: &[f32],
        c_in: usize,
        multiplier: usize,
        kernel: usize,
        stride: usize,
        affine: &Affine,
    ) -> Self {
        let cm = c_in * multiplier;
        let kk = kernel * kernel;
        assert_eq!(weight.len(), cm * kk);
        let mut w = vec![0.0; kk * cm];
        for o in 0..cm {
            for t in 0..kk {
                w[t * cm + o] = weight[o * kk + t] * affine.scale[o];
            }
        }
        Self {
            kernel,
            stride,
            c_in,
            multiplier,
            weight: w,
            bias: affine.shift.clone(),
        }
    }

    pub fn forward(&self, x: &Act) -> Act {
        assert_eq!(x.c, self.c_in, "depthwise input channels");
        let (k, s, m) = (self.kernel, self.stride, self.multiplier);
        let cm = self.c_in * m;
        let (oh, ow) = (x.h.div_ceil(s), x.w.div_ceil(s));
        let (top, _) = same_padding(x.h, k, s);
        let (left, _) = same_padding(x.w, k, s);
        let mut out = Act::zeros(x.n, oh, ow, cm);
        out.data
            .par_chunks_mut(ow * cm)
            .enumerate()
            .for_each(|(row, dst)| {
                wide(
                    #[inline(always)]
                    || {
                        let (frame, oy) = (row / oh, row % oh);
                        for (ox, acc) in dst.chunks_exact_mut(cm).enumerate() {
                            acc.copy_from_slice(&self.bias);
                            for ky in 0..k {
                                let iy = (oy * s + ky) as isize - top as isize;
                                if iy < 0 || iy >= x.h as isize {
                                    continue;
                                }
                                for kx in 0..k {
                                    let ix = (ox * s + kx) as isize - left as isize;
                                    if ix < 0 || ix >= x.w as isize {
                                        continue;
                                    }
                                    let input = x.pixel(frame, iy as usize, ix as usize);
                                    let w =
                                        &self.weight[(ky * k + kx) * cm..(ky * k + kx + 1) * cm];
                                    if m == 1 {
                                        for ((a, v), w) in acc.iter_mut().zip(input).zip(w) {
                                            *a += v * w;
                                        }
                                    } else {
                                        for ((group, v), w) in acc
                                            .chunks_exact_mut(m)
                                            .zip(input)
                                            .zip(w.chunks_exact(m))
                                        {
                                            for (a, w) in group.iter_mut().zip(w) {
                                                *a += v * w;
                                            }
                                        }
                                    }
                                }
                            }
                        }
                    },
                )
            });
        out
    }
}

/// 3x3-style pooling with TF `SAME` padding; padded cells take no part (TF's max pool pads
/// with -inf, its average pool divides by the cells inside).
pub fn pool_same(x: &Act, kernel: usize, stride: usize, max: bool) -> Act {
    let (oh, ow) = (x.h.div_ceil(stride), x.w.div_ceil(stride));
    let (top, _) = same_padding(x.h, kernel, stride);
    let (left, _) = same_padding(x.w, kernel, stride);
    let c = x.c;
    let mut out = Act::zeros(x.n, oh, ow, c);
    out.data
        .par_chunks_mut(ow * c)
        .enumerate()
        .for_each(|(row, dst)| {
            wide(
                #[inline(always)]
                || {
                    let (frame, oy) = (row / oh, row % oh);
                    let y0 = (oy * stride).saturating_sub(top);
                    let y1 = (oy * stride + kernel - top).min(x.h);
                    for (ox, acc) in dst.chunks_exact_mut(c).enumerate() {
                        let x0 = (ox * stride).saturating_sub(left);
                        let x1 = (ox * stride + kernel - left).min(x.w);
                        acc.fill(if max { f32::NEG_INFINITY } else { 0.0 });
                        for iy in y0..y1 {
                            for ix in x0..x1 {
                                let input = x.pixel(frame, iy, ix);
                                for (a, &v) in acc.iter_mut().zip(input) {
                                    *a = if max { a.max(v) } else { *a + v };
                                }
                            }
                        }
                        if !max {
                            let cells = ((y1 - y0) * (x1 - x0)) as f32;
                            acc.iter_mut().for_each(|a| *a /= cells);
                        }
                    }
                },
            )
        });
    out
}

/// Mean over H and W per frame and channel: `[N, 1, 1, C]`.
pub fn spatial_mean(x: &Act) -> Act {
    let mut out = Act::zeros(x.n, 1, 1, x.c);
    let plane = x.h * x.w;
    for (frame, acc) in out.data.chunks_exact_mut(x.c).enumerate() {
        let mut sum = vec![0f64; x.c];
        for px in x.data[frame * plane * x.c..(frame + 1) * plane * x.c].chunks_exact(x.c) {
            for (s, &v) in sum.iter_mut().zip(px) {
                *s += f64::from(v);
            }
        }
        for (a, s) in acc.iter_mut().zip(sum) {
            *a = (s / plane as f64) as f32;
        }
    }
    out
}

/// `x + b` with `b` `[N, 1, 1, C]` broadcast over H and W.
pub fn add_per_frame(mut x: Act, b: &Act) -> Act {
    assert_eq!((b.n, b.h, b.w, b.c), (x.n, 1, 1, x.c));
    let (plane, c) = (x.h * x.w, x.c);
    for (frame, block) in x.data.chunks_exact_mut(plane * c).enumerate() {
        let add = &b.data[frame * c..(frame + 1) * c];
        for px in block.chunks_exact_mut(c) {
            px.iter_mut().zip(add).for_each(|(v, a)| *v += a);
        }
    }
    x
}

/// Channel-wise concatenation `[a, b]`.
pub fn concat_channels(a: &Act, b: &Act) -> Act {
    assert_eq!((a.n, a.h, a.w), (b.n, b.h, b.w));
    let c = a.c + b.c;
    let mut data = Vec::with_capacity(a.n * a.h * a.w * c);
    for (pa, pb) in a.data.chunks_exact(a.c).zip(b.data.chunks_exact(b.c)) {
        data.extend_from_slice(pa);
        data.extend_from_slice(pb);
    }
    Act::from_data(a.n, a.h, a.w, c, data)
}

/// One axis of TF1's legacy bilinear resize, per output index: `src = dst * in / out`,
/// `i0 = floor(src)`, `i1 = min(i0 + 1, in - 1)` and the weight of `i1`.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    frac: f32,
}

fn legacy_taps(input: usize, output: usize) -> Vec<Tap> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|o| {
            let src = o as f32 * scale;
            let i0 = (src.floor() as usize).min(input - 1);
            Tap {
                i0,
                i1: (i0 + 1).min(input - 1),
                frac: src - i0 as f32,
            }
        })
        .collect()
}

/// One output pixel of the legacy resize, in TF's own arithmetic (`top = tl + (tr - tl) * dx`,
/// the same for the bottom row, then `top + (bottom - top) * dy`), into `dst`.
#[inline(always)]
fn bilinear_pixel(x: &Act, frame: usize, ty: Tap, tx: Tap, dst: &mut [f32]) {
    let (tl, tr) = (x.pixel(frame, ty.i0, tx.i0), x.pixel(frame, ty.i0, tx.i1));
    let (bl, br) = (x.pixel(frame, ty.i1, tx.i0), x.pixel(frame, ty.i1, tx.i1));
    for (i, d) in dst.iter_mut().enumerate() {
        let top = tl[i] + (tr[i] - tl[i]) * tx.frac;
        let bottom = bl[i] + (br[i] - bl[i]) * tx.frac;
        *d = top + (bottom - top) * ty.frac;
    }
}

/// `tf.image.resize_bilinear(x, [out_h, out_w])` with TF1 defaults (align_corners=False,
/// half_pixel_centers=False).
pub fn resize_bilinear_legacy(x: &Act, out_h: usize, out_w: usize) -> Act {
    let (ty, tx) = (legacy_taps(x.h, out_h), legacy_taps(x.w, out_w));
    let c = x.c;
    let mut out = Act::zeros(x.n, out_h, out_w, c);
    out.data
        .par_chunks_mut(out_w * c)
        .enumerate()
        .for_each(|(row, dst)| {
            wide(
                #[inline(always)]
                || {
                    let (frame, oy) = (row / out_h, row % out_h);
                    for (t, px) in tx.iter().zip(dst.chunks_exact_mut(c)) {
                        bilinear_pixel(x, frame, ty[oy], *t, px);
                    }
                },
            )
        });
    out
}

/// `projection · relu(affine(resize_bilinear_legacy(x)))` per output pixel, without
/// materialising the upsampled `[out_h, out_w, C]` features: LaneNet's ×8 upsampled 128-channel
/// instance features would be 64 MiB a frame, read once by a 1x1 convolution to a handful of
/// channels. The affine (a batch norm) runs after the resize, in TF's order: it commutes with
/// the resize in exact arithmetic, but not in f32 where the projection cancels large terms.
/// `projection` is `[D, C]`; the result is `[N, out_h, out_w, D]`.
pub fn resize_affine_relu_project(
    x: &Act,
    out_h: usize,
    out_w: usize,
    affine: &Affine,
    projection: &[f32],
) -> Act {
    let c = x.c;
    let d = projection.len() / c;
    assert_eq!(projection.len(), d * c);
    let (ty, tx) = (legacy_taps(x.h, out_h), legacy_taps(x.w, out_w));
    let mut out = Act::zeros(x.n, out_h, out_w, d);
    // Tasks of the output rows one input row spans (8 for LaneNet's ×8): their taps share
    // input rows, whose horizontal interpolation (`tl + (tr - tl) * dx`, TF's first step) is
    // then done once per task (each input row at most twice), not once per output row. The
    // interpolated rows (two of `out_w * C` floats) are kept per rayon job, not made per task.
    let rows = out_h.div_ceil(x.h).max(1);
    out.data
        .par_chunks_mut(rows * out_w * d)
        .enumerate()
        .for_each_init(
            || (AcrossRows::default(), vec![0f32; c]),
            |(across, feature), (task, dst)| {
                wide(
                    #[inline(always)]
                    || {
                        for (r, dst) in dst.chunks_exact_mut(out_w * d).enumerate() {
                            let row = task * rows + r;
                            let (frame, oy) = (row / out_h, row % out_h);
                            let tap = ty[oy];
                            let (top, bottom) = across.rows(x, frame, tap.i0, tap.i1, &tx);
                            for (ox, px) in dst.chunks_exact_mut(d).enumerate() {
                                let (top, bottom) = (&top[ox * c..][..c], &bottom[ox * c..][..c]);
                                for ((((v, &t), &b), s), sh) in feature
                                    .iter_mut()
                                    .zip(top)
                                    .zip(bottom)
                                    .zip(&affine.scale)
                                    .zip(&affine.shift)
                                {
                                    let resized = t + (b - t) * tap.frac;
                                    *v = (resized * s + sh).max(0.0);
                                }
                                for (e, p) in px.iter_mut().zip(projection.chunks_exact(c)) {
                                    *e = dot(feature, p);
                                }
                            }
                        }
                    },
                )
            },
        );
    out
}

/// Input rows of one frame interpolated across to the output width (`[out_w, C]` each), the
/// last two asked for: consecutive output rows of an upsample read the same two input rows.
#[derive(Default)]
struct AcrossRows {
    slots: [Across; 2],
}

/// One input row interpolated across, and which it is.
#[derive(Default)]
struct Across {
    /// (frame, input row), once filled.
    key: Option<(usize, usize)>,
    row: Vec<f32>,
}

impl AcrossRows {
    /// Input rows `i0` and `i1` of `frame`, interpolated across with the column taps `tx`.
    #[inline(always)]
    fn rows(
        &mut self,
        x: &Act,
        frame: usize,
        i0: usize,
        i1: usize,
        tx: &[Tap],
    ) -> (&[f32], &[f32]) {
        let slot0 = self.slot(x, frame, i0, tx, None);
        let slot1 = self.slot(x, frame, i1, tx, Some(slot0));
        let [a, b] = &self.slots;
        let pick = |s: usize| if s == 0 { &a.row[..] } else { &b.row[..] };
        (pick(slot0), pick(slot1))
    }

    /// The slot holding input row `y` of `frame`, interpolating it into a slot other than
    /// `keep` if no slot holds it.
    #[inline(always)]
    fn slot(&mut self, x: &Act, frame: usize, y: usize, tx: &[Tap], keep: Option<usize>) -> usize {
        if let Some(s) = (0..2).find(|&s| self.slots[s].key == Some((frame, y))) {
            return s;
        }
        let s = match keep {
            Some(k) => 1 - k,
            None => (0..2).find(|&s| self.slots[s].key.is_none()).unwrap_or(0),
        };
        let Across { key, row } = &mut self.slots[s];
        row.resize(tx.len() * x.c, 0.0);
        for (t, dst) in tx.iter().zip(row.chunks_exact_mut(x.c)) {
            let (l, r) = (x.pixel(frame, y, t.i0), x.pixel(frame, y, t.i1));
            for ((d, &l), &r) in dst.iter_mut().zip(l).zip(r) {
                *d = l + (r - l) * t.frac;
            }
        }
        *key = Some((frame, y));
        s
    }
}

/// A dot product in eight independent f32 lanes (so the compiler vectorises it without
/// reassociating one long sum).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for i in 0..8 {
            lanes[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    lanes.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A direct, obviously-correct SAME convolution on NHWC for the tests.
    fn naive_conv(x: &Act, oihw: &[f32], c_out: usize, k: usize, s: usize) -> Act {
        let (oh, ow) = (x.h.div_ceil(s), x.w.div_ceil(s));
        let (top, _) = same_padding(x.h, k, s);
        let (left, _) = same_padding(x.w, k, s);
        let mut out = Act::zeros(x.n, oh, ow, c_out);
        for f in 0..x.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    for o in 0..c_out {
                        let mut acc = 0f64;
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * s + ky) as isize - top as isize;
                                let ix = (ox * s + kx) as isize - left as isize;
                                if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                    continue;
                                }
                                let px = x.pixel(f, iy as usize, ix as usize);
                                for c in 0..x.c {
                                    acc += f64::from(px[c])
                                        * f64::from(oihw[((o * x.c + c) * k + ky) * k + kx]);
                                }
                            }
                        }
                        out.data[((f * oh + oy) * ow + ox) * c_out + o] = acc as f32;
                    }
                }
            }
        }
        out
    }

    fn ramp(len: usize, seed: f32) -> Vec<f32> {
        (0..len).map(|i| (i as f32 * 0.37 + seed).sin()).collect()
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn convolutions_match_a_direct_sum_at_every_border() {
        // Odd and even sizes, both strides, 1x1 and 3x3, two frames.
        for (h, w, c_in, c_out, k, s) in [
            (7, 9, 3, 5, 3, 1),
            (7, 9, 3, 5, 3, 2),
            (8, 6, 4, 3, 3, 2),
            (5, 4, 6, 7, 1, 1),
            // 3x3 stride 1 runs Winograd's F(2x2, 3x3): odd and even sides, one-pixel frames,
            // more channels than one vector.
            (9, 13, 19, 24, 3, 1),
            (1, 1, 4, 3, 3, 1),
            (2, 3, 5, 2, 3, 1),
            (64, 6, 8, 8, 3, 1),
            // Tasks of three tile rows (six output rows): the last holds five.
            (35, 20, 16, 12, 3, 1),
        ] {
            let x = Act::from_data(2, h, w, c_in, ramp(2 * h * w * c_in, 0.1));
            let oihw = ramp(c_out * c_in * k * k, 0.7);
            let conv = Conv::new(&oihw, [c_out, c_in, k, k], s, None, false);
            let got = conv.forward(&x);
            let want = naive_conv(&x, &oihw, c_out, k, s);
            assert_eq!((got.h, got.w), (want.h, want.w));
            assert!(max_diff(&got.data, &want.data) < 1e-5, "{h}x{w} k{k} s{s}");
        }
    }

    #[test]
    fn a_frame_convolves_to_the_same_bits_in_any_batch() {
        // Tasks never straddle frames and their size depends only on the frame's, so each
        // frame's result is the same whatever it is batched with (both convolution paths).
        for (k, s) in [(3, 1), (3, 2)] {
            let (h, w, c_in, c_out) = (34, 20, 16, 12);
            let x = Act::from_data(3, h, w, c_in, ramp(3 * h * w * c_in, 0.5));
            let conv = Conv::new(
                &ramp(c_out * c_in * k * k, 0.2),
                [c_out, c_in, k, k],
                s,
                None,
                true,
            );
            let batch = conv.forward(&x);
            let frame = h * w * c_in;
            let one = conv.forward(&Act::from_data(
                1,
                h,
                w,
                c_in,
                x.data[frame..2 * frame].to_vec(),
            ));
            assert_eq!(
                one.data,
                batch.data[one.data.len()..2 * one.data.len()],
                "k{k} s{s}"
            );
        }
    }

    #[test]
    fn every_instruction_set_computes_the_same_bits() {
        use crate::simd::{detected, tests_only::force, Level};
        let x = Act::from_data(2, 10, 14, 24, ramp(2 * 10 * 14 * 24, 0.3));
        let bn = Affine {
            scale: ramp(16, 0.5),
            shift: ramp(16, 1.5),
        };
        let winograd = Conv::new(&ramp(16 * 24 * 9, 0.2), [16, 24, 3, 3], 1, Some(&bn), true);
        let direct = Conv::new(&ramp(16 * 24 * 9, 0.2), [16, 24, 3, 3], 2, Some(&bn), false);
        let depthwise = Depthwise::new(
            &ramp(48 * 9, 0.8),
            24,
            2,
            3,
            1,
            &Affine {
                scale: ramp(48, 0.1),
                shift: ramp(48, 0.6),
            },
        );
        let pointwise = Conv::new(&ramp(16 * 24, 0.9), [16, 24, 1, 1], 1, None, false);
        let run = || {
            let y = winograd.forward(&x);
            let embedded = resize_affine_relu_project(&y, 80, 112, &bn, &ramp(4 * 16, 2.0));
            [
                y.data,
                direct.forward(&x).data,
                depthwise.forward(&x).data,
                pool_same(&x, 3, 2, false).data,
                resize_bilinear_legacy(&x, 20, 28).data,
                embedded.data,
                pointwise.forward(&x).data,
                x.clone().map(|v| v * 0.5 - 0.25).data,
                x.clone().zip_map(&x, |a, b| a * b + 1.0).data,
            ]
            .map(|v| v.into_iter().map(f32::to_bits).collect::<Vec<u32>>())
        };
        let levels: Vec<Level> = [Level::Baseline, Level::Avx2, Level::Avx512]
            .into_iter()
            .filter(|&l| l <= detected())
            .collect();
        let results: Vec<_> = levels
            .iter()
            .map(|&l| {
                force(Some(l));
                let r = run();
                force(None);
                r
            })
            .collect();
        for (l, r) in levels.iter().zip(&results).skip(1) {
            assert!(r == &results[0], "{l:?} differs from the baseline");
        }
    }

    #[test]
    fn fused_affine_and_relu_equal_applying_them_after() {
        let x = Act::from_data(1, 5, 5, 2, ramp(50, 0.3));
        let oihw = ramp(3 * 2 * 9, 0.9);
        let bn = Affine {
            scale: vec![0.5, -2.0, 1.5],
            shift: vec![0.1, 0.2, -0.3],
        };
        let fused = Conv::new(&oihw, [3, 2, 3, 3], 1, Some(&bn), true).forward(&x);
        let mut plain = Conv::new(&oihw, [3, 2, 3, 3], 1, None, false).forward(&x);
        bn.apply(&mut plain);
        let plain = plain.map(|v| v.max(0.0));
        assert!(max_diff(&fused.data, &plain.data) < 1e-5);
    }

    #[test]
    fn depthwise_with_multiplier_is_a_grouped_convolution() {
        let (c_in, m, k) = (3, 2, 3);
        let x = Act::from_data(1, 6, 5, c_in, ramp(6 * 5 * c_in, 0.2));
        let weight = ramp(c_in * m * k * k, 1.1);
        let identity = Affine {
            scale: vec![1.0; c_in * m],
            shift: vec![0.0; c_in * m],
        };
        for s in [1, 2] {
            let got = Depthwise::new(&weight, c_in, m, k, s, &identity).forward(&x);
            // The same as a dense convolution whose weight is zero off the groups.
            let mut dense = vec![0.0; c_in * m * c_in * k * k];
            for o in 0..c_in * m {
                let c = o / m;
                for t in 0..k * k {
                    dense[(o * c_in + c) * k * k + t] = weight[o * k * k + t];
                }
            }
            let want = naive_conv(&x, &dense, c_in * m, k, s);
            assert!(max_diff(&got.data, &want.data) < 1e-5, "stride {s}");
        }
    }

    #[test]
    fn pooling_ignores_padded_cells() {
        // 3x3 input 1..=9, 3x3 window, stride 2: same_padding(3, 3, 2) = (1, 1), so the
        // windows cover rows/cols [-1, 2) and [1, 4): four real cells each.
        let x = Act::from_data(1, 3, 3, 1, (1..=9).map(|v| v as f32).collect());
        let avg = pool_same(&x, 3, 2, false);
        let max = pool_same(&x, 3, 2, true);
        assert_eq!(avg.data, vec![3.0, 4.0, 6.0, 7.0]);
        assert_eq!(max.data, vec![5.0, 6.0, 8.0, 9.0]);
    }

    #[test]
    fn legacy_resize_maps_without_half_pixel_offset() {
        let x = Act::from_data(1, 1, 2, 1, vec![0.0, 1.0]);
        let up = resize_bilinear_legacy(&x, 1, 4);
        // src = dst * 2 / 4: 0, 0.5, 1, 1.5 → clamped to the last input.
        assert_eq!(up.data, vec![0.0, 0.5, 1.0, 1.0]);
    }

    #[test]
    fn fused_resize_affine_relu_projection_equals_the_four_steps() {
        // An even ×4 upsample, and one whose output rows do not divide into the input's (its
        // tasks straddle frames and reuse no interpolated row by position alone).
        for (h, w, out_h, out_w) in [(3, 4, 12, 16), (5, 3, 13, 7)] {
            let x = Act::from_data(2, h, w, 9, ramp(2 * h * w * 9, 0.4));
            let projection = ramp(2 * 9, 2.0);
            let affine = Affine {
                scale: ramp(9, 0.5),
                shift: ramp(9, 1.5),
            };
            let fused = resize_affine_relu_project(&x, out_h, out_w, &affine, &projection);
            let mut up = resize_bilinear_legacy(&x, out_h, out_w);
            affine.apply(&mut up);
            let up = up.map(|v| v.max(0.0));
            let want: Vec<f32> = up
                .data
                .chunks_exact(9)
                .flat_map(|f| {
                    projection
                        .chunks_exact(9)
                        .map(|p| f.iter().zip(p).map(|(a, b)| a * b).sum::<f32>())
                        .collect::<Vec<_>>()
                })
                .collect();
            assert_eq!(fused.data.len(), want.len());
            assert!(
                max_diff(&fused.data, &want) < 1e-5,
                "{h}x{w} to {out_h}x{out_w}"
            );
        }
    }
}
