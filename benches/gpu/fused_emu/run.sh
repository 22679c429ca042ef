#!/usr/bin/env bash
# CPU-side check of kernels/cuda/fused.cu's qkv_rope_inplace and swiglu_rms_cat (bf16 and f32) without a GPU:
# common.cuh + fused.cu compiled as host C++ (prep.py, emu_pre.h), one host thread per CUDA thread, against a
# double reference (emu_main.cpp). Checks indexing, paths, tails, reductions; not timing, PTX or NVRTC.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$here/../../.."
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cp "$here"/emu_pre.h "$here"/emu_main.cpp "$here"/../vec_emu/prelude.h "$tmp"/
python3 "$here/prep.py" "$root" "$tmp/fu_host.cpp"
g++ -std=c++20 -O2 -pthread -w -o "$tmp/emu" "$tmp/emu_main.cpp"
"$tmp/emu"
