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
# `run` does, within about 10 minutes on an H100 or H200:
#   1. the VLM parity tests (tests/vlm_parity.rs: logits within 1e-4 of transformers and peft,
#      identical greedy tokens, batched = alone, bf16/f16 near f32) with the models on the GPU;
#   2. tools/bench_vlm_transformers.py on the same GPU: transformers (SDPA attention) and
#      lkalert's bench_vlm, bf16 and f32, batch 1 and 8, 16 new tokens, per-stage times and
#      samples/s;
#   3. the full-size pack served: make_random_pack writes a Qwen2.5-VL-3B-shaped pack (random
#      weights, 7.5 GB of bf16), `lkalert serve --device cuda` serves it, and lkalert-loadtest
#      offers it more than it can answer for 60 s (frames and CAN of one OpenLKA clip, carried
#      in gpu-check/data): model answers per second (the paper's figure for 3B is 2.29 samples/s
#      on an RTX 5090), seconds to ready, and /metrics.
# Everything it prints goes to OUT (default gpu-check/out, or $OUT when that is set):
# gpu.txt, parity.txt, bench.txt, serve.txt.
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

# The programs `run` needs there: the CUDA builds, and the CPU-only tools.
PROGRAMS=(bench_vlm vlm_parity lkalert make_random_pack lkalert-loadtest)
# One OpenLKA clip (frames and CSV) for the load generator: the data folder is not there.
LOAD_CLIP=CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12

prepare() {
  export LKALERT_CUDA_VERSION="${LKALERT_CUDA_VERSION:-13.0}"
  tools/build-cuda.sh --bin bench_vlm --bin lkalert --test vlm_parity
  cargo build --release --locked --bin make_random_pack
  cargo build --release --locked -p lkalert-loadtest
  local target="${LKALERT_CUDA_TARGET:-target/cuda-$LKALERT_CUDA_VERSION}/release"
  local parity
  parity="$(parity_binary "$target")"
  rm -rf "$pack" && mkdir -p "$pack/data"
  # Stripped, about 48 MB each (candle's kernels as PTX text); xz makes them about 6 MB to
  # carry.
  strip -o "$pack/bench_vlm" "$target/bench_vlm"
  strip -o "$pack/vlm_parity" "$parity"
  strip -o "$pack/lkalert" "$target/lkalert"
  strip -o "$pack/make_random_pack" target/release/make_random_pack
  strip -o "$pack/lkalert-loadtest" target/release/lkalert-loadtest
  xz -T0 -6 "${PROGRAMS[@]/#/$pack/}"
  mkdir -p "$pack/data/$LOAD_CLIP"
  cp -r "../shared/data/openlka-failure-sample/$LOAD_CLIP/." "$pack/data/$LOAD_CLIP/"
  ls -l "$pack"
  echo "carry $pack/ with the checkout and run: tools/gpu-check.sh run"
}

# Unpacks the prepared programs (Python's lzma: the GPU machine need not have xz).
unpack() {
  local name
  for name in "${PROGRAMS[@]}"; do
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
  local bin_serve="$pack/lkalert" bin_maker="$pack/make_random_pack" bin_load="$pack/lkalert-loadtest"
  local serve_pack=/tmp/lkalert-gpu-check/pack3b serve_data="$pack/data" load_rate=8 load_s=60
  if ((dry)); then
    # The CPU build, a small checkpoint, one short setting: checks this script, not speed.
    device=cpu
    cargo build --release --locked --bin bench_vlm
    cargo test --release --locked --test vlm_parity --no-run
    bin_bench=target/release/bench_vlm
    bin_parity="$(parity_binary target/release)"
    checkpoint=/tmp/lkalert-gpu-check/tiny
    bench_args=(--dtype f32 --batch 1 --steps 1 --tiny)
    # The embedded default instead of a 7.5 GB pack, briefly, on the CPU.
    cargo build --release --locked --bin lkalert
    cargo build --release --locked -p lkalert-loadtest
    bin_serve=target/release/lkalert bin_maker= bin_load=target/release/lkalert-loadtest
    serve_pack= serve_data=../shared/data/openlka-failure-sample load_rate=2 load_s=5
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

  echo "== full-size pack served ($device)" >&2
  serve_full_size 2>&1 | tee "$out/serve.txt" || { echo "serving FAILED" >&2; failed=1; }
  return "$failed"
}

# Step 3: the pack written there, served on the device, loaded past its capacity. Uses run's
# locals (device, the programs, the pack folder, the load's rate and length).
serve_full_size() {
  local pack_args=() port=18433
  if [[ -n $serve_pack ]]; then
    [[ -f $serve_pack/lkalert-pack.toml ]] || "$bin_maker" --out "$serve_pack"
    pack_args=(--model-pack "$serve_pack")
  fi
  local started=$SECONDS
  "$bin_serve" serve --bind "127.0.0.1:$port" "${pack_args[@]}" --device "$device" \
    --max-deadline-ms 60000 --default-deadline-ms 30000 --queue-capacity 256 &
  local server=$!
  local ready=
  for _ in $(seq 900); do
    if "$bin_serve" healthcheck --url "http://127.0.0.1:$port/readyz" >/dev/null 2>&1; then ready=1; break; fi
    kill -0 "$server" 2>/dev/null || break
    sleep 0.2
  done
  if [[ -z $ready ]]; then
    echo "the server did not become ready"; kill "$server" 2>/dev/null || true; return 1
  fi
  echo "ready after $((SECONDS - started)) s"
  local status=0
  "$bin_load" --target "http://127.0.0.1:$port" --data "$serve_data" --rate "$load_rate" \
    --duration "$load_s" --deadline-ms 30000 --max-in-flight 64 --drain-s 60 --check-metrics || status=1
  "$python" -c 'import sys, urllib.request; sys.stdout.write(urllib.request.urlopen(sys.argv[1]).read().decode())' \
    "http://127.0.0.1:$port/metrics" | grep -E '^lkalert_(samples_processed_total|batch_size_(sum|count)|batch_cost_seconds|answers_total|degraded_total)' || true
  kill -TERM "$server"
  wait "$server" || status=1
  return "$status"
}

case "${1:-}" in
  prepare) prepare ;;
  run) shift; run "$@" ;;
  *) echo "usage: tools/gpu-check.sh prepare | run [OUT] [--dry-run]" >&2; exit 2 ;;
esac
