#!/usr/bin/env bash
# Session 8: the wgmma flash kernels (attention_flash_hopper.cu) on an sm_90 card
# (Kernels::wgmma_flash; CLEANGATE_WGMMA=1 / 0 on / off), checked and measured in one call:
# 0. The flash table: g4 / g4b / g8 must be within 5e-3 of v1 (another accumulation unit: not bitwise), g4s
#    (V's descriptor offsets swapped) must not. If g4b or g8 fails there, the rest runs with CLEANGATE_WGMMA=0.
# 1. The dense serve with CLEANGATE_WGMMA=0 and =1; the CUDA tests a kernel change touches, with
#    CLEANGATE_WGMMA=1 (kernels unit tests: the flash op against the CPU reference; the parity and cuda_graphs
#    CUDA cases); the dense serve with =0 again; the dense serve + sparse sweep with the wgmma kernels.
#    Each step only with its time left under CAP, so a short lease still answers the first questions.
# 2. Spaced serves: the dense serve at --gap-ms 200, the PyTorch baseline at 0 and 200, the SM clock logged.
#   run(command="CAP=570 bash benches/gpu/s8c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s8c
# The wgmma kernels explicitly (the binaries' default may be either), off again below if the table fails.
export CLEANGATE_WGMMA=1
gpu_flash_table "v1|v4|v8|v9|g4|g4b|g8|g4s|default"
grep -E "OPTIONAL FAMILY" "$OUT/flash_variants.log" | cut -c1-600
wg_ok=1
grep -E "^flash (g4b|g8) " "$OUT/flash_variants.log" | grep -qv " ok$" && wg_ok=0
grep -qE "^flash (g4b|g8) " "$OUT/flash_variants.log" || wg_ok=0
echo "wgmma kernels usable: $wg_ok"
[ "$wg_ok" = 1 ] || export CLEANGATE_WGMMA=0
# Each step only with the time it needs left under CAP (a short lease still gets the first answers).
if [ "$wg_ok" = 1 ]; then
  [ "$(cap_left)" -gt 55 ] && gpu_dense wgmma0_1 "$BIN" CLEANGATE_WGMMA=0
  [ "$(cap_left)" -gt 30 ] && gpu_dense wgmma1_2 "$BIN" CLEANGATE_WGMMA=1
fi
[ "$(cap_left)" -gt 50 ] && gpu_tests_core
[ "$wg_ok" = 1 ] && [ "$(cap_left)" -gt 30 ] && gpu_dense wgmma0_3 "$BIN" CLEANGATE_WGMMA=0
if [ "$(cap_left)" -gt 60 ]; then
  t=$(( $(cap_left) - 5 )); [ "$t" -gt 110 ] && t=110
  timeout "$t" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/sweep.log" 2>&1
  echo "---- dense + sweep, CLEANGATE_WGMMA=$CLEANGATE_WGMMA (rc $?) at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (dense|reuse|delete) " "$OUT/sweep.log" | head -24
fi
gpu_spaced_serves
echo "rc:$rcs total $(el) s"
