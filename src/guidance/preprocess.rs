//! Input preparation exactly as the public test script does it: `cv2.resize(frame, (512, 256),
//! interpolation=cv2.INTER_LINEAR)` on the uint8 BGR frame, then `x / 127.5 - 1`.
//!
//! OpenCV's uint8 INTER_LINEAR is fixed point: per-axis weights `round((1 - f) * 2048)` and
//! `round(f * 2048)` with the half-pixel source `(d + 0.5) * in / out - 0.5` clamped to the edges;
//! a horizontal pass in integers, then the vertical blend
//! `((b0 * (h0 >> 4)) >> 16) + ((b1 * (h1 >> 4)) >> 16) + 2) >> 2`. An exact 2x downscale on
//! both axes is delegated by OpenCV to INTER_AREA (a rounded 2x2 mean), and so it is here.

use anyhow::{bail, Result};
use image::RgbImage;

/// Network input width and height (the public `cv2.resize(image, (512, 256))`).
pub const INPUT_WIDTH: usize = 512;
pub const INPUT_HEIGHT: usize = 256;

const COEF_SCALE: f32 = 2048.0;

/// Source index and fixed-point weights of one output position along an axis.
#[derive(Clone, Copy)]
struct Tap {
    index: usize,
    next: usize,
    w0: i32,
    w1: i32,
}

fn axis_taps(input: usize, output: usize) -> Vec<Tap> {
    let scale = 1.0 / (output as f64 / input as f64);
    (0..output)
        .map(|d| {
            let mut f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as isize;
            f -= s as f32;
            if s < 0 {
                (f, s) = (0.0, 0);
            }
            if s >= input as isize - 1 {
                (f, s) = (0.0, input as isize - 1);
            }
            let index = s as usize;
            Tap {
                index,
                next: (index + 1).min(input - 1),
                w0: ((1.0 - f) * COEF_SCALE).round_ties_even() as i32,
                w1: (f * COEF_SCALE).round_ties_even() as i32,
            }
        })
        .collect()
}

/// Resizes interleaved 3-channel uint8 pixels (`width x height`, row-major) like OpenCV's
/// `cv2.resize(..., interpolation=INTER_LINEAR)`. Channel order is untouched.
pub fn resize_linear_u8(
    src: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
) -> Result<Vec<u8>> {
    if width == 0 || height == 0 || src.len() != width * height * 3 {
        bail!(
            "resize: expected {width}x{height}x3 = {} bytes, got {}",
            width * height * 3,
            src.len()
        );
    }
    if width == 2 * out_w && height == 2 * out_h {
        return Ok(halve(src, width, out_w, out_h));
    }
    let xs = axis_taps(width, out_w);
    let ys = axis_taps(height, out_h);
    // Horizontal pass of every source row that some output row needs (scaled by 2048).
    let horizontal = |row: usize| -> Vec<i32> {
        let line = &src[row * width * 3..(row + 1) * width * 3];
        let mut out = Vec::with_capacity(out_w * 3);
        for t in &xs {
            for c in 0..3 {
                out.push(line[t.index * 3 + c] as i32 * t.w0 + line[t.next * 3 + c] as i32 * t.w1);
            }
        }
        out
    };
    let mut cache: Vec<Option<Vec<i32>>> = vec![None; height];
    let mut dst = Vec::with_capacity(out_w * out_h * 3);
    for t in &ys {
        for r in [t.index, t.next] {
            if cache[r].is_none() {
                cache[r] = Some(horizontal(r));
            }
        }
        let (h0, h1) = (
            cache[t.index].as_ref().unwrap(),
            cache[t.next].as_ref().unwrap(),
        );
        for (a, b) in h0.iter().zip(h1) {
            let v = (((t.w0 * (a >> 4)) >> 16) + ((t.w1 * (b >> 4)) >> 16) + 2) >> 2;
            dst.push(v.clamp(0, 255) as u8);
        }
        // Rows below the current window are never needed again.
        if t.index > 0 {
            cache[t.index - 1] = None;
        }
    }
    Ok(dst)
}

/// OpenCV's INTER_AREA fast path for an exact 2x2 reduction: `(a + b + c + d + 2) >> 2`.
fn halve(src: &[u8], width: usize, out_w: usize, out_h: usize) -> Vec<u8> {
    let mut dst = Vec::with_capacity(out_w * out_h * 3);
    for y in 0..out_h {
        let (r0, r1) = (2 * y * width * 3, (2 * y + 1) * width * 3);
        for x in 0..out_w {
            for c in 0..3 {
                let i = 2 * x * 3 + c;
                let sum = src[r0 + i] as u32
                    + src[r0 + i + 3] as u32
                    + src[r1 + i] as u32
                    + src[r1 + i + 3] as u32;
                dst.push(((sum + 2) >> 2) as u8);
            }
        }
    }
    dst
}

/// An RGB frame of any size → the 512x256 BGR uint8 image LaneNet sees (`cv2.imread` gives BGR).
pub fn resize_frame_bgr(frame: &RgbImage) -> Result<Vec<u8>> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let mut bgr = frame.as_raw().clone();
    for px in bgr.chunks_exact_mut(3) {
        px.swap(0, 2);
    }
    resize_linear_u8(&bgr, w, h, INPUT_WIDTH, INPUT_HEIGHT)
}

/// `image / 127.5 - 1.0` (the public script computes it in float64, then feeds float32), in
/// place order (HWC).
pub fn normalise_hwc(bgr: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bgr.iter().map(|&v| (v as f64 / 127.5 - 1.0) as f32)
}

/// `image / 127.5 - 1.0` (the public script computes it in float64, then feeds float32), HWC → CHW.
pub fn normalise_chw(bgr: &[u8], width: usize, height: usize) -> Vec<f32> {
    let plane = width * height;
    let mut out = vec![0f32; 3 * plane];
    for (i, px) in bgr.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (px[c] as f64 / 127.5 - 1.0) as f32;
        }
    }
    out
}
