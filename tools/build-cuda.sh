#!/usr/bin/env bash
# Compiles lkalert with `--features cuda` on a machine without a GPU or a CUDA install, so the
# CUDA code is compiled (and cannot rot) wherever the CPU build is: the library (every model,
# the device choice) and candle's CUDA kernels (to PTX).
#
# The CUDA compiler and headers come from NVIDIA's PyPI wheels: nvcc, the NVVM front end, the
# runtime and C runtime headers, and CCCL. They are unpacked into a toolkit tree under
# target/cuda-toolkit-<version> (reused by later runs). No driver or GPU is needed to build:
# candle's kernels are compiled to PTX for CUDA_COMPUTE_CAP (default 90, H100/H200), which the
# driver compiles on first use. A driver compiles PTX only from a CUDA as old as its own, so
# build for the oldest CUDA the target machines' drivers run: LKALERT_CUDA_VERSION picks one
# of the pinned sets below (default 13.0, the CUDA of the 580 drivers).
#
# Linking a program (any cargo target besides the library) needs the CUDA libraries it calls
# into (the driver's libcuda, cuBLAS, cuBLASLt, cuRAND, NVRTC). This machine has none, so the
# link is made against stub libraries written here: each defines, under the real library's
# soname, the functions the CUDA bindings (cudarc) refer to. The program then loads the real
# libraries where it runs (a GPU machine's driver; cuBLAS, cuRAND, NVRTC and the CUDA runtime
# from its CUDA install or PyTorch's NVIDIA wheels on LD_LIBRARY_PATH).
#
#   tools/build-cuda.sh                        # the library and the kernels (no GPU needed)
#   tools/build-cuda.sh --bin lkalert          # and links target/cuda-13.0/release/lkalert
#   LKALERT_CUDA_VERSION=13.4 CUDA_COMPUTE_CAP=80 tools/build-cuda.sh
#
# Needs python3 with venv and pip, binutils (nm) and a C compiler (cc), and network access to
# PyPI on the first run.
set -euo pipefail
cd "$(dirname "$0")/.."

version="${LKALERT_CUDA_VERSION:-13.0}"
case "$version" in
  # The newest CUDA that the pinned cudarc (Cargo.lock) knows is 13.4 (13.5 is refused by
  # its build script).
  13.4) wheel_version=13.4.92 cccl=13.3.4.3.1 ;;
  13.0) wheel_version=13.0.88 cccl=13.0.85 ;;
  *) echo "LKALERT_CUDA_VERSION=$version: pinned sets are 13.0 and 13.4" >&2; exit 2 ;;
esac
wheels=(
  "nvidia-cuda-nvcc==${wheel_version}"
  "nvidia-nvvm==${wheel_version}"
  "nvidia-cuda-crt==${wheel_version}"
  "nvidia-cuda-runtime==${wheel_version}"
  "nvidia-cuda-cccl==${cccl}"
)

toolkit="${LKALERT_CUDA_TOOLKIT:-target/cuda-toolkit-$version}"
if [[ ! -x "$toolkit/nvidia/cu13/bin/nvcc" ]] || ! "$toolkit/nvidia/cu13/bin/nvcc" --version | grep "V${wheel_version}" >/dev/null; then
  rm -rf "$toolkit"
  echo "fetching the CUDA $version compiler from PyPI into $toolkit" >&2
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
# A target folder per CUDA version, so neither the CPU build's binaries nor another CUDA's
# bindings are reused.
export CARGO_TARGET_DIR="${LKALERT_CUDA_TARGET:-target/cuda-$version}"
nvcc --version | tail -1
cargo build --release --locked --features cuda --lib
[[ $# -eq 0 ]] && exit 0

# Stub libraries for the link, from the symbols the compiled bindings leave undefined; they go
# in the toolkit's lib folder, where cudarc's build script points the linker. candle's
# mixture-of-experts kernels are compiled to machine code and call the CUDA runtime, which the
# runtime wheel has (under its soname only).
stubs="$CARGO_TARGET_DIR/cuda-stubs"
rm -rf "$stubs" && mkdir -p "$stubs"
ln -sf libcudart.so.13 "$cuda_root/lib/libcudart.so"
nm -u "$CARGO_TARGET_DIR"/release/deps/libcudarc-*.rlib 2>/dev/null | awk '{print $NF}' |
  grep -E '^(cu[A-Z]|cublas|curand|nvrtc)' | sort -u |
  awk -v dir="$stubs" '{
    lib = "cuda"
    if ($1 ~ /^cublasLt/) lib = "cublasLt"
    else if ($1 ~ /^cublas/) lib = "cublas"
    else if ($1 ~ /^curand/) lib = "curand"
    else if ($1 ~ /^nvrtc/) lib = "nvrtc"
    print "void " $1 "(void) {}" > (dir "/" lib ".c")
  }'
declare -A soname=([cuda]=libcuda.so.1 [cublas]=libcublas.so.13 [cublasLt]=libcublasLt.so.13
                   [curand]=libcurand.so.10 [nvrtc]=libnvrtc.so.13)
for lib in "${!soname[@]}"; do
  [[ -f "$stubs/$lib.c" ]] || : >"$stubs/$lib.c"
  cc -shared -fPIC -o "$cuda_root/lib/lib$lib.so" -Wl,-soname,"${soname[$lib]}" "$stubs/$lib.c"
done
cargo build --release --locked --features cuda "$@"
