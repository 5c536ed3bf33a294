#!/usr/bin/env python3
"""PyTorch's bf16 GEMM on the shapes of `examples/bf16_gemm_bench.rs`, on this CPU: the
reference for lkalert's bf16 prompt kernels in the same run (torch.nn.functional.linear, the
product transformers' Qwen2.5-VL layers call; weights stored (n, k) as in a checkpoint).

    python tools/bench_bf16_gemm_torch.py [--rounds N] [--threads 2]
"""

import argparse
import time

import torch

SHAPES = [
    ("decoder q/o 1190x2048x2048", 1190, 2048, 2048),
    ("decoder gate/up 1190x11008x2048", 1190, 11008, 2048),
    ("decoder down 1190x2048x11008", 1190, 2048, 11008),
    ("vision qkv 4040x3840x1280", 4040, 3840, 1280),
    ("vision mlp up 4040x3420x1280", 4040, 3420, 1280),
    ("vision mlp down 4040x1280x3420", 4040, 1280, 3420),
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    for name, m, n, k in SHAPES:
        g = torch.Generator().manual_seed(0)
        a = (torch.rand(m, k, generator=g) * 2 - 1).to(torch.bfloat16)
        w = (torch.rand(n, k, generator=g) * 0.2 - 0.1).to(torch.bfloat16)
        torch.nn.functional.linear(a, w)  # warm-up
        best = float("inf")
        for _ in range(args.rounds):
            t = time.perf_counter()
            torch.nn.functional.linear(a, w)
            best = min(best, time.perf_counter() - t)
        print(f"{name}: torch {best:.3f} s {2 * m * n * k / best / 1e9:.1f} GFLOP/s")


if __name__ == "__main__":
    main()
