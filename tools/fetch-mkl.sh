#!/usr/bin/env bash
# Installs the parts of Intel MKL that lkalert's matrix products load at run time (vlm::mkl):
# the runtime library, its core, its sequential threading layer and the CPU kernels, from the
# pinned PyPI wheel (Intel Simplified Software License), into ${LKALERT_MKL_DIR:-/opt/lkalert/mkl}.
# As root it also puts that folder on the loader's path (ld.so.conf.d); otherwise it prints the
# LKALERT_MKL setting to use. Nothing is done when MKL is already on the loader's path. Without
# MKL every product is candle's, and a bf16 pack computes in f32 on the CPU (and says so).
set -euo pipefail

version=2026.2.2
wheel="mkl-${version}-py2.py3-none-manylinux_2_28_x86_64.whl"
url="https://files.pythonhosted.org/packages/79/bb/558b5279eaf1e830371d061c52dc81ed21fd15e15cb3bde14db00d8e7477/${wheel}"
sha256=da6a4d229212bd108929feab917e250bbed701320b84fdec47676e313c4e6152
dir="${LKALERT_MKL_DIR:-/opt/lkalert/mkl}"

ldconfig=$(command -v ldconfig || echo /sbin/ldconfig)
# No `grep -q`: under pipefail its early exit would fail ldconfig with SIGPIPE.
if "$ldconfig" -p 2>/dev/null | grep 'libmkl_sequential\.so\.3 ' >/dev/null \
   && "$ldconfig" -p 2>/dev/null | grep 'libmkl_rt\.so\.3 ' >/dev/null; then
  exit 0
fi
if [[ "$(uname -m)" != x86_64 ]]; then
  echo "fetch-mkl: MKL is x86-64 only; skipped" >&2
  exit 0
fi
root=$([[ "$(id -u)" == 0 ]] && echo yes || echo no)
need=()
command -v curl >/dev/null || need+=(curl ca-certificates)
command -v unzip >/dev/null || need+=(unzip)
if ((${#need[@]})); then
  if [[ "$root" != yes ]]; then
    echo "fetch-mkl: needs ${need[*]} (install them, or run as root)" >&2
    exit 1
  fi
  apt-get update
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${need[@]}"
fi

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
echo "fetch-mkl: downloading ${wheel} (229 MB)" >&2
curl -fsSL --retry 3 -o "$tmp/$wheel" "$url"
echo "${sha256}  $tmp/$wheel" | sha256sum -c --quiet -
libs=(libmkl_rt.so.3 libmkl_core.so.3 libmkl_sequential.so.3 libmkl_intel_lp64.so.3
      libmkl_def.so.3 libmkl_mc3.so.3 libmkl_avx2.so.3 libmkl_avx512.so.3 libmkl_avx10.so.3)
unzip -q -j -o "$tmp/$wheel" "${libs[@]/#/mkl-${version}.data/data/lib/}" -d "$tmp/lib"
mkdir -p "$dir"
cp "$tmp"/lib/* "$dir"/
if [[ "$root" == yes ]]; then
  echo "$dir" > /etc/ld.so.conf.d/lkalert-mkl.conf
  "$ldconfig"
  echo "fetch-mkl: MKL ${version} in $dir, on the loader's path" >&2
else
  echo "fetch-mkl: MKL ${version} in $dir; not root, so set LKALERT_MKL=$dir/libmkl_rt.so.3" >&2
fi
