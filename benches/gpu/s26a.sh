#!/usr/bin/env bash
# Session 26, on the machine s25a/s25b/s25c ran on (H100): the GEMM widening's default settled by alternating
# the heuristic's 8 candidates alone (CLEANGATE_ACC_GEMM_WIDE=0) with the wide search (all), twice, over issue 6/7's
# target arms. Logs packed in $OUT/s26a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=200 bash benches/gpu/s26a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s26a
gpu_setup s26a
for round in 1 2; do
  [ "$(cap_left)" -gt 40 ] && CLEANGATE_ACC_GEMM_WIDE=0 SWEEP_TIMEOUT=45 gpu_sweep "narrow$round" "$BIN" "${TARGET_ARMS[@]}"
  [ "$(cap_left)" -gt 40 ] && CLEANGATE_ACC_GEMM_WIDE=1 SWEEP_TIMEOUT=45 gpu_sweep "all$round" "$BIN" "${TARGET_ARMS[@]}"
done
echo "rc:$rcs total $(el) s"
