#!/usr/bin/env bash
# Session 31 (H100): the plain key loop with S's registers cleared before each tile's S (so the last P does not stay
# live through the P·V: tma2s spilled 36 bytes at its 128-register cap in s31a). (1) ptxas' report, the kernels'
# flash_tma CUDA test, the short flash table; (2) the sweep's target arms: the default, CLEANGATE_FLASH_TMA=s (the
# split forced: tma2s at 375 / 605 rows), =plain (session 30's choice), =s again.
#   run(command="CAP=330 bash benches/gpu/s31c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s31c
gpu_setup s31c
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -6
CLEANGATE_FLASH_TABLE=short FLASH_TIMEOUT=90 gpu_flash_table "default|tma[12]s?"
echo "tests done at $(el) s"
for v in 1 s plain s2; do
  [ "$(cap_left)" -gt 60 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=${v%2} SWEEP_TIMEOUT=75 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v"; grep -E "^  (llm|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
echo "rc:$rcs total $(el) s"
