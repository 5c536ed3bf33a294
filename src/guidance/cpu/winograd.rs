//! Winograd's F(2x2, 3x3) for the 3x3, stride-1 `SAME` convolutions, which are most of
//! LaneNet's arithmetic (the detail branch, the aggregation, both heads).
//!
//! Each 2x2 block of outputs ("tile") is computed from the 4x4 input patch around it as
//! `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` (Lavin & Gray, "Fast Algorithms for Convolutional Neural
//! Networks", 2015): summed over the input channels, the element-wise product becomes 16
//! independent GEMMs of `[tiles, c_in] · [c_in, c_out]`, 16 multiplications per tile and pair
//! of channels where the direct convolution spends 36 (2.25× fewer). The transforms are sums
//! and differences (and halves, in the weights' transform, done once at load in f64), so the
//! rounding stays close to the direct sum's; `tests/guidance_parity.rs` holds the whole graph
//! to TensorFlow's.
//!
//! Work is split like the direct convolution's: tasks of whole tile rows of one frame, sized so
//! a task's transformed input and products stay in a core's L2, each GEMM single-threaded, so a
//! frame's outputs do not depend on its batch or the thread count.

use rayon::prelude::*;

use super::kernels::{copy_row_span, matmul, rows_per_task, Act, PATCH_BUDGET};
use crate::simd::wide;

/// The 16 elements of a transformed 4x4 tile.
const TILE: usize = 16;

/// The weights of one 3x3 convolution, transformed.
#[derive(Debug, Clone)]
pub struct Winograd {
    c_in: usize,
    c_out: usize,
    /// `[16, c_in, c_out]`: `G g Gᵀ` of every (input, output) channel pair, one `[c_in, c_out]`
    /// matrix per tile element.
    u: Vec<f32>,
}

/// `G`, the weights' transform: a 3-tap filter to 4 points.
const G: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

impl Winograd {
    /// `weight`: `[(ky, kx, c_in), c_out]` row-major, as [`super::kernels::Conv`] keeps it.
    pub fn new(weight: &[f32], c_in: usize, c_out: usize) -> Self {
        assert_eq!(
            weight.len(),
            9 * c_in * c_out,
            "3x3 weight of the wrong size"
        );
        let mut u = vec![0.0f32; TILE * c_in * c_out];
        for c in 0..c_in {
            for o in 0..c_out {
                let g = |ky: usize, kx: usize| {
                    f64::from(weight[((ky * 3 + kx) * c_in + c) * c_out + o])
                };
                // G g, then (G g) Gᵀ.
                let mut gg = [[0.0f64; 3]; 4];
                for (xi, row) in gg.iter_mut().enumerate() {
                    for (kx, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|ky| G[xi][ky] * g(ky, kx)).sum();
                    }
                }
                for xi in 0..4 {
                    for nu in 0..4 {
                        let v: f64 = (0..3).map(|kx| gg[xi][kx] * G[nu][kx]).sum();
                        u[((xi * 4 + nu) * c_in + c) * c_out + o] = v as f32;
                    }
                }
            }
        }
        Self { c_in, c_out, u }
    }

    /// The convolution of `x` into `out` (same height and width, `c_out` channels), with
    /// `epilogue` applied to every output pixel's channels once they are final.
    pub fn forward(&self, x: &Act, out: &mut Act, epilogue: impl Fn(&mut [f32]) + Sync) {
        let (ci, co) = (self.c_in, self.c_out);
        assert_eq!(x.c, ci, "convolution input channels");
        assert_eq!((out.n, out.h, out.w, out.c), (x.n, x.h, x.w, co));
        let (h, w) = (x.h, x.w);
        let (tile_rows, tile_cols) = (h.div_ceil(2), w.div_ceil(2));
        let per_tile_row = tile_cols * TILE * (ci + co);
        let rows = rows_per_task(tile_rows, PATCH_BUDGET / per_tile_row.max(1));
        let row_len = w * co;
        // (frame, first tile row, its output rows), frame by frame.
        let mut tasks: Vec<(usize, usize, &mut [f32])> = Vec::new();
        for (frame, block) in out.data.chunks_mut(h * row_len).enumerate() {
            for (b, dst) in block.chunks_mut(2 * rows * row_len).enumerate() {
                tasks.push((frame, b * rows, dst));
            }
        }
        tasks.into_par_iter().for_each(|(frame, first, dst)| {
            wide(
                #[inline(always)]
                || {
                    // The thread's buffers, taken out and put back (not borrowed through a
                    // closure, so the loops stay inlined in `wide`).
                    let mut taken = SCRATCH.take();
                    let s = &mut taken;
                    let count = (dst.len() / row_len).div_ceil(2);
                    let tiles = count * tile_cols;
                    s.v.resize(TILE * tiles * ci, 0.0);
                    s.m.resize(TILE * tiles * co, 0.0);
                    s.patch.resize(TILE * ci, 0.0);
                    s.db.resize(TILE * ci, 0.0);
                    s.ma.resize(8 * co, 0.0);
                    for r in 0..count {
                        for tx in 0..tile_cols {
                            let t = r * tile_cols + tx;
                            gather_patch(x, frame, 2 * (first + r), 2 * tx, &mut s.patch);
                            transform_input(&s.patch, ci, tiles, t, &mut s.db, &mut s.v);
                        }
                    }
                    for e in 0..TILE {
                        matmul(
                            tiles,
                            co,
                            ci,
                            &mut s.m[e * tiles * co..(e + 1) * tiles * co],
                            &s.v[e * tiles * ci..(e + 1) * tiles * ci],
                            &self.u[e * ci * co..(e + 1) * ci * co],
                        );
                    }
                    let out_rows = dst.len() / row_len;
                    for r in 0..count {
                        for tx in 0..tile_cols {
                            let t = r * tile_cols + tx;
                            let (y0, x0) = (2 * r, 2 * tx);
                            transform_output(
                                &s.m,
                                co,
                                tiles,
                                t,
                                (y0, x0),
                                (out_rows, w),
                                &mut s.ma,
                                dst,
                            );
                        }
                    }
                    for px in dst.chunks_exact_mut(co) {
                        epilogue(px);
                    }
                    SCRATCH.set(taken);
                },
            )
        });
    }
}

/// The 4x4 input patch whose outputs start at (y0, x0): rows y0-1..y0+3, columns x0-1..x0+3,
/// zeros outside the frame (the `SAME` padding of a 3x3 stride-1 convolution is one pixel on
/// every side). `patch` is `[16, c]`, row-major over the patch.
#[inline(always)]
fn gather_patch(x: &Act, frame: usize, y0: usize, x0: usize, patch: &mut [f32]) {
    let c = x.c;
    for i in 0..4 {
        let row = &mut patch[i * 4 * c..(i + 1) * 4 * c];
        let iy = (y0 + i) as isize - 1;
        if iy < 0 || iy >= x.h as isize {
            row.fill(0.0);
            continue;
        }
        copy_row_span(x, frame, iy as usize, x0 as isize - 1, 4, row);
    }
}

/// `out = a ∘ b` channel by channel (`∘` a sum or difference): written over slices so the
/// compiler vectorises it across the channels.
#[inline(always)]
fn combine(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
        *o = f(a, b);
    }
}

/// `Bᵀ d B` of one patch into tile `t` of the 16 `[tiles, c]` matrices of `v`, with
/// `Bᵀ = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]`. `db` holds `d B`
/// (`[16, c]`) on the way.
#[inline(always)]
fn transform_input(patch: &[f32], c: usize, tiles: usize, t: usize, db: &mut [f32], v: &mut [f32]) {
    let at = |i: usize, j: usize| (i * 4 + j) * c;
    // d B: each patch row's four pixels to four points.
    for i in 0..4 {
        let p = |j: usize| &patch[at(i, j)..at(i, j) + c];
        let (row, _) = db[at(i, 0)..].split_at_mut(4 * c);
        let (r0, rest) = row.split_at_mut(c);
        let (r1, rest) = rest.split_at_mut(c);
        let (r2, r3) = rest.split_at_mut(c);
        combine(r0, p(0), p(2), |a, b| a - b);
        combine(r1, p(1), p(2), |a, b| a + b);
        combine(r2, p(2), p(1), |a, b| a - b);
        combine(r3, p(1), p(3), |a, b| a - b);
    }
    // Bᵀ (d B): the same over the rows, each result into its matrix's row t.
    for nu in 0..4 {
        let r = |i: usize| &db[at(i, nu)..at(i, nu) + c];
        let mut put = |xi: usize, a: &[f32], b: &[f32], f: fn(f32, f32) -> f32| {
            let dst = ((xi * 4 + nu) * tiles + t) * c;
            combine(&mut v[dst..dst + c], a, b, f);
        };
        put(0, r(0), r(2), |a, b| a - b);
        put(1, r(1), r(2), |a, b| a + b);
        put(2, r(2), r(1), |a, b| a - b);
        put(3, r(1), r(3), |a, b| a - b);
    }
}

/// `Aᵀ m A` of tile `t` of the 16 `[tiles, c]` products into the 2x2 outputs at (y0, x0) of
/// `dst` (`rows` rows of `w` pixels, `c` channels), leaving out those past its edge, with
/// `Aᵀ = [[1, 1, 1, 0], [0, 1, -1, -1]]`. `ma` holds `m A` (`[8, c]`) on the way.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn transform_output(
    m: &[f32],
    c: usize,
    tiles: usize,
    t: usize,
    (y0, x0): (usize, usize),
    (rows, w): (usize, usize),
    ma: &mut [f32],
    dst: &mut [f32],
) {
    let e = |xi: usize, nu: usize| &m[((xi * 4 + nu) * tiles + t) * c..][..c];
    // m A: each row of four points to two.
    for xi in 0..4 {
        let (first, second) = ma[xi * 2 * c..(xi + 1) * 2 * c].split_at_mut(c);
        for ((((a, b), &m0), &m1), (&m2, &m3)) in first
            .iter_mut()
            .zip(second.iter_mut())
            .zip(e(xi, 0))
            .zip(e(xi, 1))
            .zip(e(xi, 2).iter().zip(e(xi, 3)))
        {
            *a = m0 + m1 + m2;
            *b = m1 - m2 - m3;
        }
    }
    // Aᵀ (m A), straight into the output pixels.
    for j in 0..2 {
        let r = |xi: usize| &ma[(xi * 2 + j) * c..(xi * 2 + j + 1) * c];
        for i in 0..2 {
            let (oy, ox) = (y0 + i, x0 + j);
            if oy >= rows || ox >= w {
                continue;
            }
            let out = &mut dst[(oy * w + ox) * c..(oy * w + ox + 1) * c];
            let terms = out.iter_mut().zip(r(0)).zip(r(1)).zip(r(2)).zip(r(3));
            if i == 0 {
                terms.for_each(|((((o, &t0), &t1), &t2), _)| *o = t0 + t1 + t2);
            } else {
                terms.for_each(|((((o, _), &t1), &t2), &t3)| *o = t1 - t2 - t3);
            }
        }
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Per-thread buffers of a task, reused across tasks.
#[derive(Default)]
struct Scratch {
    /// One input patch, `[16, c_in]`, and its `d B`.
    patch: Vec<f32>,
    db: Vec<f32>,
    /// One tile's `m A`, `[8, c_out]`.
    ma: Vec<f32>,
    /// The task's transformed input, `[16, tiles, c_in]`.
    v: Vec<f32>,
    /// Their products with the transformed weights, `[16, tiles, c_out]`.
    m: Vec<f32>,
}
