#!/usr/bin/env bash
# Session 27: why does our accumulating GEMM's main loop run at about half the tensor cores' rate (s27c / s27d)?
# Builds kernels/cuda/gemm_hopper.cu (after common.cuh, as NVRTC sees it) with the card's own nvcc for sm_90a and
# prints ptxas' report (registers, spills, and any "wgmma ... serialized" performance warning), then the SASS of each
# kernel: the HGMMA count and what follows each HGMMA (a WARPGROUP.DEPBAR / ARRIVES after every one would mean ptxas
# serialised the wgmma). No Rust binary is needed; the SASS is kept in $OUT/sass_*.txt.
#   run(command="bash benches/gpu/s27e.sh", kind="nvidia-h100-x1")
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 1
OUT_BACK="${OUT:-/tmp/s27e_back}"
mkdir -p "$OUT_BACK"
NVCC="$(command -v nvcc || echo /usr/local/cuda/bin/nvcc)"
CUOBJDUMP="$(command -v cuobjdump || echo /usr/local/cuda/bin/cuobjdump)"
src=/tmp/gemm_hopper_full.cu
cat kernels/cuda/common.cuh kernels/cuda/gemm_hopper.cu > "$src"
"$NVCC" --version | tail -2
"$NVCC" -arch=sm_90a -cubin -std=c++17 -O3 -Xptxas -v,-warn-spills,-warn-lmem-usage -o /tmp/gemm_hopper.cubin "$src" \
  > "$OUT_BACK/ptxas.txt" 2>&1
echo "nvcc rc $?"
cat "$OUT_BACK/ptxas.txt"
for k in gemm_acc_hopper_n128 gemm_acc_hopper_n192 gemm_acc_hopper_n256; do
  "$CUOBJDUMP" -sass -fun "$k" /tmp/gemm_hopper.cubin > "$OUT_BACK/sass_$k.txt" 2>&1
  echo "---- $k: $(grep -c HGMMA "$OUT_BACK/sass_$k.txt") HGMMA, $(grep -c 'WARPGROUP.DEPBAR' "$OUT_BACK/sass_$k.txt") WARPGROUP.DEPBAR, $(grep -c 'WARPGROUP.ARRIVE' "$OUT_BACK/sass_$k.txt") WARPGROUP.ARRIVE, $(grep -cE 'LDL|STL' "$OUT_BACK/sass_$k.txt") local ld/st"
  grep -n -A2 HGMMA "$OUT_BACK/sass_$k.txt" | sed -E 's/ +/ /g' | cut -c1-150 | head -24
done
