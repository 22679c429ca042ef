#!/usr/bin/env bash
# CPU-side check of kernels/cuda/attention_flash.cu (and attn_probe_maps of attention.cu) without a GPU: an emulator runs the kernels' own C++ with
# 128 host threads per block and the warp-collective PTX (ldmatrix[.trans], mma.m16n8k16 bf16, shfl) done
# by exchanging lane values, and compares against a double-precision reference (outputs and probe). It
# checks the indexing, tiling, masking, online softmax and probe logic under the documented PTX fragment
# layouts; it cannot check the layouts themselves, timing, or NVRTC. cp.async and wgmma are run eagerly (a copy
# lands, a product accumulates, at issue) and, with EMU_LAZY=1, at the wait that covers them (catches reads before
# the wait). EMU_VARS=g8p,g4p (passed through) keeps only those benchmark configurations and skips the split,
# strided and key-group checks: ≈ 1.5 min instead of tens of minutes on 2 cores.
# Also, when clang-14 is present, compiles the .cu to PTX for sm_80 (a syntax and unrolling check).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$here/../../.."
tmp="$(mktemp -d)"
cp "$here"/emu_pre.h "$here"/emu_helpers.h "$here"/emu_main.cpp "$tmp"/
python3 "$here/prep.py" "$root" "$tmp/fl_host.cpp"
g++ -std=c++20 -O2 -pthread -w -o "$tmp/emu" "$tmp/emu_main.cpp"
echo "== eager cp.async"; "$tmp/emu"
echo "== lazy cp.async"; EMU_LAZY=1 "$tmp/emu"
if command -v clang-14 >/dev/null; then
  cat "$root/kernels/cuda/common.cuh" "$root/kernels/cuda/attention_flash.cu" \
    "$root/kernels/cuda/attention_flash_variants.cu" > "$tmp/fl.cu"
  clang-14 -x cuda --cuda-device-only -nocudainc -nocudalib --cuda-gpu-arch=sm_80 -Xclang -target-feature \
    -Xclang +ptx70 -std=c++17 -O3 -include "$here/shim.h" -S -o "$tmp/fl.ptx" "$tmp/fl.cu"
  echo "clang-14 PTX: $(grep -c 'mma.sync' "$tmp/fl.ptx") mma.sync, $(grep -c '\.local' "$tmp/fl.ptx") .local lines"
fi
rm -rf "$tmp"
