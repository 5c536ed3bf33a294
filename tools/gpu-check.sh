#!/usr/bin/env bash
# The VLM's checks on a GPU, in two halves: `prepare` here (builds the CUDA programs), `run` on
# the GPU machine (a repo checkout with the prepared folder beside it; NVIDIA driver, PyTorch
# and transformers installed; no Rust toolchain, no network).
#
#   tools/gpu-check.sh prepare        # CUDA build, stripped and packed into gpu-check/
#   tools/gpu-check.sh run [OUT]      # there: parity, then the 3B-shaped benchmark
#   tools/gpu-check.sh run --dry-run  # here: the same steps on the CPU with the CPU build,
#                                     # a small checkpoint and one decode step
#
# `run` does, within about 8 minutes on an H100 or H200:
#   1. the VLM parity tests (tests/vlm_parity.rs: logits within 1e-4 of transformers and peft,
#      identical greedy tokens, batched = alone, bf16/f16 near f32) with the models on the GPU;
#   2. tools/bench_vlm_transformers.py on the same GPU: transformers (SDPA attention) and
#      lkalert's bench_vlm, bf16 and f32, batch 1 and 8, 16 new tokens, per-stage times and
#      samples/s.
# Everything it prints goes to OUT (default gpu-check/out, or $OUT when that is set):
# gpu.txt, parity.txt, bench.txt.
#
# A failing step does not stop the next; the exit status says whether all passed. PYTHON names
# the interpreter with torch and transformers (default python3).
#
# The programs are built for CUDA 13.0 (LKALERT_CUDA_VERSION), the oldest CUDA 13 driver, and
# compute capability 90; they load cuBLAS, cuRAND, NVRTC and the CUDA runtime from PyTorch's
# NVIDIA wheels there.
set -euo pipefail
cd "$(dirname "$0")/.."
pack=gpu-check
python="${PYTHON:-python3}"

# The newest vlm_parity test binary cargo built under a target's release folder.
parity_binary() {
  ls -t "$1"/deps/vlm_parity-* | grep -v '\.d$' | head -1
}

prepare() {
  export LKALERT_CUDA_VERSION="${LKALERT_CUDA_VERSION:-13.0}"
  tools/build-cuda.sh --bin bench_vlm --test vlm_parity
  local target="${LKALERT_CUDA_TARGET:-target/cuda-$LKALERT_CUDA_VERSION}/release"
  local parity
  parity="$(parity_binary "$target")"
  rm -rf "$pack" && mkdir -p "$pack"
  # Stripped, about 48 MB each (candle's kernels as PTX text); xz makes them about 6 MB to
  # carry.
  strip -o "$pack/bench_vlm" "$target/bench_vlm"
  strip -o "$pack/vlm_parity" "$parity"
  xz -T0 -6 "$pack/bench_vlm" "$pack/vlm_parity"
  ls -l "$pack"
  echo "carry $pack/ with the checkout and run: tools/gpu-check.sh run"
}

# Unpacks the prepared programs (Python's lzma: the GPU machine need not have xz).
unpack() {
  local name
  for name in bench_vlm vlm_parity; do
    if [[ -f "$pack/$name.xz" && ! -x "$pack/$name" ]]; then
      "$python" -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' \
        "$pack/$name.xz" "$pack/$name"
      chmod +x "$pack/$name"
    fi
  done
}

# The folders of PyTorch's NVIDIA wheels that hold the CUDA libraries the programs load.
cuda_library_path() {
  "$python" - <<'EOF'
import os
import nvidia  # a namespace package: one folder per installed NVIDIA wheel set
found = set()
for base in nvidia.__path__:
    for root, _, files in os.walk(base):
        if any(f.startswith(("libcublas.so", "libcurand.so", "libnvrtc.so", "libcudart.so"))
               for f in files):
            found.add(root)
print(":".join(sorted(found)))
EOF
}

run() {
  local dry=0 out="${OUT:-$pack/out}"
  for arg in "$@"; do
    case "$arg" in
      --dry-run) dry=1 ;;
      *) out="$arg" ;;
    esac
  done
  mkdir -p "$out"
  local device=cuda bin_parity="$pack/vlm_parity" bin_bench="$pack/bench_vlm"
  local checkpoint=/tmp/lkalert-gpu-check/ckpt3b
  local bench_args=(--dtype bf16 --dtype f32 --batch 1 --batch 8 --steps 16)
  if ((dry)); then
    # The CPU build, a small checkpoint, one short setting: checks this script, not speed.
    device=cpu
    cargo build --release --locked --bin bench_vlm
    cargo test --release --locked --test vlm_parity --no-run
    bin_bench=target/release/bench_vlm
    bin_parity="$(parity_binary target/release)"
    checkpoint=/tmp/lkalert-gpu-check/tiny
    bench_args=(--dtype f32 --batch 1 --steps 1 --tiny)
  else
    unpack
    export LD_LIBRARY_PATH="$(cuda_library_path)${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
  fi
  "$python" -c 'import torch, transformers; print("torch", torch.__version__, "transformers", transformers.__version__)' |
    tee -a "$out/gpu.txt"

  local failed=0
  echo "== parity ($device)" >&2
  LKALERT_TEST_DEVICE=$device LKALERT_REPO_ROOT="$PWD" "$bin_parity" --test-threads 1 \
    image_embeddings matches_transformers matches_peft batched_equals_unbatched half_precision 2>&1 |
    tee "$out/parity.txt" || { echo "parity FAILED" >&2; failed=1; }

  echo "== benchmark ($device)" >&2
  PYTHONUNBUFFERED=1 "$python" tools/bench_vlm_transformers.py --device "$device" \
    --checkpoint "$checkpoint" --candle-bin "$bin_bench" "${bench_args[@]}" 2>&1 |
    tee "$out/bench.txt" || { echo "benchmark FAILED" >&2; failed=1; }
  return "$failed"
}

case "${1:-}" in
  prepare) prepare ;;
  run) shift; run "$@" ;;
  *) echo "usage: tools/gpu-check.sh prepare | run [OUT] [--dry-run]" >&2; exit 2 ;;
esac
