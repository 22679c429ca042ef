#!/usr/bin/env bash
# Session 31 (H100): the cost-model choice of the TMA flash kernels (tma1s, the key split of 64-row CTAs, where the
# chain of key tiles is long: 605 rows, both views' reuse, the last layer's 56 rows; tma2 / tma1 elsewhere).
# (1) the kernels' flash_tma CUDA test and the service's CUDA suites on the new default; (2) the sweep's target arms:
# the default, CLEANGATE_FLASH_TMA=plain (session 30's choice), the default again.
#   run(command="CAP=330 bash benches/gpu/s31b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s31b
gpu_setup s31b
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -12
echo "tests done at $(el) s"
for v in 1 plain 1b; do
  [ "$(cap_left)" -gt 60 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=${v%b} SWEEP_TIMEOUT=75 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v"; grep -E "^  (llm|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
echo "rc:$rcs total $(el) s"
