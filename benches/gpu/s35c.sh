#!/usr/bin/env bash
# Session 35, one call for the trim's CUDA tests, its A/B and the rollout (machine starts had failed): (1) the CUDA
# tests of the trimmed layer before the skip layer (skip_mechanisms, refresh_engine, cuda_graphs; no timing if one fails);
# (2) issue 7's rollout, the five arms in one run (300 serves an arm, W = 400 ms, contention phase); (3) issue 6's
# full sweep; (4) the target arms' sweep with the trim off / on / off (CLEANGATE_TRIM_BEFORE_SKIP, one binary,
# one process each) with the time left. Predicted: LLM −0.05 to −0.07 ms for vc+refresh (layer 1), vp+refresh and
# delete p = 3 (layer 2); nothing for the arms that skip from layer 0. (Run on an H200; RESULTS "session 35".)
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=580 bash benches/gpu/s35c.sh", carry=[".gpubin"], kind="nvidia-h200")  # H100 or H200
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s35c
gpu_setup s35c
gpu_tests_decoder
gpu_clock_start
CAP=$(( ${CAP:-580} - 95 )) gpu_rollout_arms
[ "$(cap_left)" -gt 45 ] && SWEEP_TIMEOUT=45 gpu_sweep full "$BIN" | grep -vE "^  (vision|llm|head|serve) "
for v in off on off2; do
  [ "$(cap_left)" -gt 25 ] || break
  trim=1; case $v in off*) trim=0 ;; esac
  CLEANGATE_TRIM_BEFORE_SKIP=$trim SWEEP_TIMEOUT=$(( $(cap_left) - 3 )) gpu_sweep "trim_$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== sweep trim $v at $(el) s"
  grep -E "^  (arm|dense|vc|vp|reuse|delete)" "$OUT/sweep_trim_$v.log" | cut -c1-130
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
