#!/usr/bin/env bash
# CPU-side check of kernels/cuda/image.cu's resize_axis_u8 without a GPU: the kernel's own text, compiled for the host
# with a serial grid-stride loop (harness.cpp), chained as cuda::ops::resize_u8 chains it, against image::resize_u8's
# bytes on nine shapes (kernels/examples/resize_cases.rs). It checks the indexing and the integer arithmetic; it
# cannot check NVRTC (benches/gpu/nvrtc_check.sh does) or the launch.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$here/../../.."
tmp="$(mktemp -d)"
(cd "$root" && cargo run --release -q -p cleangate-kernels --example resize_cases -- "$tmp/cases.txt")
cp "$here/harness.cpp" "$tmp/emu.cpp"
python3 - "$root/kernels/cuda/image.cu" "$tmp/emu.cpp" <<'PY'
import sys
s = open(sys.argv[1]).read()
k = s[s.index('extern "C" __global__ void resize_axis_u8'):]
k = k[:k.index("\n}\n") + 3].replace('extern "C" __global__ ', "")
open(sys.argv[2], "a").write("\n" + k)
PY
g++ -std=c++17 -O2 -o "$tmp/emu" "$tmp/emu.cpp"
"$tmp/emu" "$tmp/cases.txt"
rm -rf "$tmp"
