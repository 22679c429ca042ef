#!/usr/bin/env bash
# CPU-side check of the 8-wide vector paths of the memory-bound kernels (gelu, swiglu_cat, rmsnorm, add_rmsnorm,
# residual_layernorm, qkv_split_rope) without a GPU: the kernels' own C++ runs on the host (one block at a
# time, its threads as host threads, __syncthreads and shuffles through a barrier), each kernel once from
# aligned buffers (vector path) and once from buffers one element off (scalar path), and the outputs are
# compared with each other and with a double reference. It cannot check NVRTC, timing or coalescing.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$here/../../.."
tmp="$(mktemp -d)"
cp "$here"/prelude.h "$here"/main.cpp "$tmp"/
python3 "$here/prep.py" "$root" "$tmp/host.cpp"
g++ -std=c++20 -O1 -pthread -w -o "$tmp/emu" "$tmp/main.cpp"
"$tmp/emu"
rm -rf "$tmp"
