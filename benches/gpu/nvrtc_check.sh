#!/usr/bin/env bash
# Compiles every kernel family with NVRTC, no GPU needed (nvrtc_check.py): run it after editing kernels/cuda/*.cu on
# a machine without a card. Fetches NVRTC once from PyPI (the nvidia-cuda-nvrtc wheel, ≈ 60 MB) into
# ${NVRTC_DIR:-/tmp/cleangate-nvrtc}. A development check only: nothing at build, test or run time needs it.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
dir="${NVRTC_DIR:-/tmp/cleangate-nvrtc}"
lib="$(find "$dir" -name 'libnvrtc.so.*' 2>/dev/null | grep -v builtins | head -1 || true)"
if [ -z "$lib" ]; then
  mkdir -p "$dir"
  python3 -m pip download -q --no-deps --only-binary=:all: -d "$dir" nvidia-cuda-nvrtc
  (cd "$dir" && python3 -m zipfile -e nvidia_cuda_nvrtc-*.whl .)
  lib="$(find "$dir" -name 'libnvrtc.so.*' | grep -v builtins | head -1)"
fi
python3 "$here/nvrtc_check.py" "$lib" "$here/../.."
