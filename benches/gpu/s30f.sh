#!/usr/bin/env bash
# Session 30 (H100): the pipelined TMA flash loop with a fence for each product (s30d: with one fence for both, ptxas
# serialised every wgmma, C7513), and the mbarrier init before the grid wait. (1) ptxas' report; (2) the kernels unit
# tests and the service's CUDA suites (default: the TMA kernels on); (3) the flash table's tma rows; (4) the sweep's target arms: default, CLEANGATE_FLASH_TMA=p, =0.
#   run(command="CAP=300 bash benches/gpu/s30f.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30f
gpu_setup s30f
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 150 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -8
gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -12
FLASH_TIMEOUT=160 gpu_flash_table "default|tma1p?|tma2p?"
for v in 1 p 0; do
  [ "$(cap_left)" -gt 70 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=$v SWEEP_TIMEOUT=75 gpu_sweep "tma$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== tma=$v"; grep -E "^  (llm|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_tma$v.log" | cut -c1-110
done
echo "rc:$rcs total $(el) s"
