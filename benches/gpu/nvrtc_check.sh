#!/usr/bin/env bash
# Compiles every kernel family with NVRTC, no GPU needed (nvrtc_check.py): what a card's first load compiles, so a
# kernel edited on a machine without a card fails here instead of on the card. .ci/run runs it. Fetches NVRTC once
# from PyPI into ${NVRTC_DIR:-/tmp/cleangate-nvrtc-13.0.88}: the nvidia-cuda-nvrtc wheel of the device image's CUDA
# (13.0; ≈ 60 MB). Nothing at build or run time needs it.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
dir="${NVRTC_DIR:-/tmp/cleangate-nvrtc-13.0.88}"
lib="$(find "$dir" -name 'libnvrtc.so.*' 2>/dev/null | grep -v builtins | head -1 || true)"
if [ -z "$lib" ]; then
  mkdir -p "$dir"
  python3 -m pip download -q --no-deps --only-binary=:all: -d "$dir" nvidia-cuda-nvrtc==13.0.88
  (cd "$dir" && python3 -m zipfile -e nvidia_cuda_nvrtc-*.whl .)
  lib="$(find "$dir" -name 'libnvrtc.so.*' | grep -v builtins | head -1)"
fi
python3 "$here/nvrtc_check.py" "$lib" "$here/../.."
