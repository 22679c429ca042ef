#!/usr/bin/env bash
# Session 35 (H100): issue 7's rollout on the final code (with 287293b's trimmed layer before the skip layer), the
# five arms in one run (dense, vc, vp, vc+refresh, vp+refresh; 300 serves each over two sessions whose windows
# start 200 ms apart, W = 400 ms, episodes of 50, the first encode of each discarded; then the contention phase of
# the refresh arms), then issue 6's full sweep (every mechanism × ratio × views, with dense, one process) with the
# time left.
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=560 bash benches/gpu/s35b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s35b
gpu_setup s35b
gpu_clock_start
CAP=$(( ${CAP:-560} - 130 )) gpu_rollout_arms
gpu_clock_summary
[ "$(cap_left)" -gt 90 ] && SWEEP_TIMEOUT=$(( $(cap_left) - 5 )) gpu_sweep full "$BIN" | grep -vE "^  (vision|llm|head|serve) "
echo "rc:$rcs total $(el) s"
