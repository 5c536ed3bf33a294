//! bf16 prompt products on this CPU, kernel against kernel, for BENCHMARKS.md ("VLM"): the
//! shapes of the LKAlert prompt on a Qwen2.5-VL-3B (1190 prompt rows through the decoder's
//! projections, 4040 patch rows through the vision tower's), each kernel that can run here
//! (`vdpbf16ps`, MKL's native bf16 GEMM, widened tiles on an f32 GEMM) on the same operands,
//! in alternating rounds, GFLOP/s per kernel and shape.
//!
//! Then the decoding products (1 and 4 rows against the LM head and an MLP weight) by each
//! matrix-vector kernel that runs here, in GB/s of weights streamed.
//!
//!     cargo run --release --example bf16_gemm_bench -- [--rounds N] [--decode-only]

use std::time::Instant;

use half::bf16;
use lkalert::vlm::bf16::{product_by, PromptKernel};
use lkalert::vlm::{dpbf16, mkl, Operand};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let rounds: usize = args
        .iter()
        .position(|a| a == "--rounds")
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("--rounds N"))
        .unwrap_or(3);
    let mut kernels = vec![PromptKernel::Widened];
    if dpbf16::available() {
        kernels.insert(0, PromptKernel::Dpbf16);
    }
    if mkl::bf16().is_ok() {
        kernels.push(PromptKernel::MklNative);
    }
    // (name, m, n, k): rows, outputs, inputs; weights stored (n, k) as in a checkpoint.
    let shapes = [
        ("decoder q/o 1190x2048x2048", 1190, 2048, 2048),
        ("decoder gate/up 1190x11008x2048", 1190, 11008, 2048),
        ("decoder down 1190x2048x11008", 1190, 2048, 11008),
        ("vision qkv 4040x3840x1280", 4040, 3840, 1280),
        ("vision mlp up 4040x3420x1280", 4040, 3420, 1280),
        ("vision mlp down 4040x1280x3420", 4040, 1280, 3420),
    ];
    println!(
        "threads {}; kernels {:?}",
        rayon::current_num_threads(),
        kernels
    );
    let decode_only = args.iter().any(|a| a == "--decode-only");
    for (name, m, n, k) in shapes.into_iter().filter(|_| !decode_only) {
        let a: Vec<bf16> = (0..m * k)
            .map(|i| bf16::from_f32(((i * 7919) % 1000) as f32 / 500.0 - 1.0))
            .collect();
        let w: Vec<bf16> = (0..n * k)
            .map(|i| bf16::from_f32(((i * 104729) % 1000) as f32 / 5000.0 - 0.1))
            .collect();
        let a_op = Operand {
            data: &a,
            transposed: false,
            ld: k,
        };
        let w_op = Operand {
            data: &w,
            transposed: true,
            ld: k,
        };
        let mut out = vec![bf16::ZERO; m * n];
        let flops = 2.0 * (m * n * k) as f64;
        let mut best = vec![f64::MAX; kernels.len()];
        let mut first: Option<Vec<bf16>> = None;
        // One warm-up call each, then alternating timed rounds.
        for round in 0..=rounds {
            for (i, &kernel) in kernels.iter().enumerate() {
                let t = Instant::now();
                product_by(kernel, (m, n, k), a_op, w_op, None, &mut out);
                let s = t.elapsed().as_secs_f64();
                if round > 0 {
                    best[i] = best[i].min(s);
                }
                // The kernels must agree (to a few bf16 units) or the timings mean nothing.
                match &first {
                    None => first = Some(out.clone()),
                    Some(f) => {
                        // Differences in units of the larger value's bf16 spacing (2^-7).
                        let worst = f
                            .iter()
                            .zip(&out)
                            .map(|(x, y)| {
                                let (x, y) = (x.to_f32(), y.to_f32());
                                (x - y).abs() / (x.abs().max(y.abs()) / 128.0).max(1e-2)
                            })
                            .fold(0f32, f32::max);
                        assert!(
                            worst <= 4.0,
                            "{kernel:?} differs by {worst} units on {name}"
                        );
                    }
                }
            }
        }
        let figures: Vec<String> = kernels
            .iter()
            .zip(&best)
            .map(|(k, s)| format!("{k:?} {:.3} s {:.1} GFLOP/s", s, flops / s / 1e9))
            .collect();
        println!("{name}: {}", figures.join(" | "));
    }
    decode(rounds);
}

/// The decoding products: `rows` activation rows against a stored `(n, k)` weight, one column
/// task per thread's share as the service makes them, by each matrix-vector kernel.
fn decode(rounds: usize) {
    use rayon::prelude::*;
    let shapes = [
        ("LM head 151936x2048", 151936, 2048),
        ("MLP up 11008x2048", 11008, 2048),
    ];
    for (name, n, k) in shapes {
        let w: Vec<bf16> = (0..n * k)
            .map(|i| bf16::from_f32(((i * 104729) % 1000) as f32 / 5000.0 - 0.1))
            .collect();
        for rows in [1usize, 4] {
            let x: Vec<bf16> = (0..rows * k)
                .map(|i| bf16::from_f32(((i * 7919) % 1000) as f32 / 500.0 - 1.0))
                .collect();
            let wide: Vec<f32> = x.iter().map(|v| v.to_f32()).collect();
            let per_task = 256;
            let tasks: Vec<usize> = (0..n).step_by(per_task).collect();
            let run = |dp: bool| {
                let t = Instant::now();
                let sums: f32 = tasks
                    .par_iter()
                    .map(|&c0| {
                        let cols = per_task.min(n - c0);
                        let mut tile = vec![0f32; rows * cols];
                        if dp {
                            dpbf16::gemv_tile(&w[c0 * k..], k, cols, k, &x, &mut tile);
                        } else {
                            lkalert::vlm::bf16::gemv_tile(
                                &w[c0 * k..],
                                k,
                                cols,
                                k,
                                &wide,
                                &mut tile,
                            );
                        }
                        tile[0]
                    })
                    .sum();
                (t.elapsed().as_secs_f64(), sums)
            };
            let mut kernels = vec![false];
            if dpbf16::available() {
                kernels.push(true);
            }
            let mut best = vec![f64::MAX; kernels.len()];
            for round in 0..=rounds * 3 {
                let mut sums = vec![];
                for (i, &dp) in kernels.iter().enumerate() {
                    let (s, sum) = run(dp);
                    sums.push(sum);
                    if round > 0 {
                        best[i] = best[i].min(s);
                    }
                }
                // The kernels must agree (their first outputs per task, summed) or the
                // timings mean nothing.
                let spread = sums.iter().fold(0f32, |m, s| m.max((s - sums[0]).abs()));
                assert!(
                    spread <= 1e-3 * sums[0].abs().max(1.0),
                    "decode kernels disagree on {name}: {sums:?}"
                );
            }
            let gb = (n * k * 2) as f64 / 1e9;
            let figures: Vec<String> = kernels
                .iter()
                .zip(&best)
                .map(|(dp, s)| {
                    let kernel = if *dp { "Dpbf16" } else { "Widening" };
                    format!("{kernel} {:.2} ms {:.1} GB/s", s * 1e3, gb / s)
                })
                .collect();
            println!("decode {name}, {rows} rows: {}", figures.join(" | "));
        }
    }
}
