#!/usr/bin/env bash
# Compiles lkalert with `--features cuda` on a machine without a GPU or a CUDA install, so the
# CUDA code is compiled (and cannot rot) wherever the CPU build is: the library (every model,
# the device choice) and candle's CUDA kernels (to PTX). Linking a binary additionally needs the
# CUDA libraries (libcuda from the driver, cudart, nvrtc, cuBLAS, cuRAND), which a CPU machine
# does not have: pass `--bin lkalert` (or any cargo arguments) where they are installed.
#
# The CUDA compiler and headers come from NVIDIA's PyPI wheels (CUDA 13): nvcc, the NVVM
# front end, the runtime and C runtime headers, and CCCL. They are unpacked into a toolkit
# tree under target/cuda-toolkit (reused by later runs). No driver or GPU is needed to build:
# candle's kernels are compiled to PTX for CUDA_COMPUTE_CAP (default 90, H100/H200), and the
# CUDA libraries are loaded at run time.
#
#   tools/build-cuda.sh                 # compiles the library and the kernels (no GPU needed)
#   tools/build-cuda.sh --bin lkalert   # and links target/cuda/release/lkalert (CUDA libs needed)
#   CUDA_COMPUTE_CAP=80 tools/build-cuda.sh
#
# Needs python3 with venv and pip, and network access to PyPI on the first run.
set -euo pipefail
cd "$(dirname "$0")/.."

toolkit="${LKALERT_CUDA_TOOLKIT:-target/cuda-toolkit}"
# The newest CUDA that the pinned cudarc (Cargo.lock) knows: 13.4 (13.5 is refused by its
# build script).
cuda_version="${LKALERT_CUDA_WHEEL_VERSION:-13.4.92}"
wheels=(
  "nvidia-cuda-nvcc==${cuda_version}"
  "nvidia-nvvm==${cuda_version}"
  "nvidia-cuda-crt==${cuda_version}"
  "nvidia-cuda-runtime==${cuda_version}"
  "nvidia-cuda-cccl==13.3.4.3.1"
)

if [[ ! -x "$toolkit/nvidia/cu13/bin/nvcc" ]] || ! "$toolkit/nvidia/cu13/bin/nvcc" --version | grep -q "V${cuda_version}"; then
  rm -rf "$toolkit"
  echo "fetching the CUDA compiler from PyPI into $toolkit" >&2
  mkdir -p "$toolkit/wheels"
  python3 -m venv "$toolkit/venv"
  "$toolkit/venv/bin/pip" download --quiet --no-deps --dest "$toolkit/wheels" "${wheels[@]}"
  for wheel in "$toolkit"/wheels/*.whl; do
    python3 -m zipfile -e "$wheel" "$toolkit/"
  done
  # Wheels do not keep file modes.
  chmod +x "$toolkit"/nvidia/cu13/bin/* "$toolkit"/nvidia/cu13/nvvm/bin/*
fi

cuda_root="$(cd "$toolkit/nvidia/cu13" && pwd)"
export CUDA_ROOT="$cuda_root" CUDA_PATH="$cuda_root" CUDA_HOME="$cuda_root"
export PATH="$cuda_root/bin:$PATH"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
# A target folder of its own, so the CPU build's binaries are not replaced.
export CARGO_TARGET_DIR="${LKALERT_CUDA_TARGET:-target/cuda}"
nvcc --version | tail -1
if [[ $# -eq 0 ]]; then
  set -- --lib
fi
cargo build --release --locked --features cuda "$@"
