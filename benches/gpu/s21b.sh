#!/usr/bin/env bash
# Session 21's third call (H100): the two refresh arms in rollout (150 serves an arm, W = 400 ms, no contention
# phase) with CLEANGATE_PDL=0 against the default (vision and head), two alternated rounds. s21a's sweep (20 ms
# spacing) gave the default −0.13 to −0.17 ms of serve p50; whether it holds at the rollout's spacing is the question.
# Run in session 21 as an inline command of the same loop (its printout: logs_s21/s21b/stdout.txt).
#   run(command="CAP=330 bash benches/gpu/s21b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s21b
gpu_setup s21b
for r in 1 2; do
  for v in 0 default; do
    [ "$(cap_left)" -gt 75 ] || break 2
    if [ "$v" = 0 ]; then set -- CLEANGATE_PDL=0; else set --; fi
    gpu_rollout_short "pdl_${v}_$r" "$BIN" 150 vc+refresh,vp+refresh "$@"
  done
done
echo "rc:$rcs total $(el) s"
