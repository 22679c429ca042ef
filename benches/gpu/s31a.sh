#!/usr/bin/env bash
# Session 31 (H100): the key-split TMA flash kernels (tma2s / tma1s: twice the warpgroups, each half of the key tiles,
# merged in shared memory) and the pipelined form with P packed after the P·V wait (203aa5b, first time on a card).
# (1) ptxas' report (registers of the 512-thread tma2s under its 128 cap; C7513 for tma2p / tma1p?); (2) the kernels'
# flash_tma CUDA test (all six TMA kernels against the mma.sync kernel); (3) the short flash table; (4) the sweep's
# target arms: default, CLEANGATE_FLASH_TMA=s, =p, and the default with PDL in the decoder too (CLEANGATE_PDL=1).
#   run(command="CAP=400 bash benches/gpu/s31a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s31a
gpu_setup s31a
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -6
CLEANGATE_FLASH_TABLE=short FLASH_TIMEOUT=90 gpu_flash_table "v1|default|tma[12][ps]?"
for v in 1 s p pdl; do
  [ "$(cap_left)" -gt 60 ] || break
  if [ "$v" = pdl ]; then
    CLEANGATE_PDL=1 CLEANGATE_VISION_TUNE=0 SWEEP_TIMEOUT=75 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  else
    CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=$v SWEEP_TIMEOUT=75 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  fi
  echo "== $v"; grep -E "^  (llm|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
echo "rc:$rcs total $(el) s"
