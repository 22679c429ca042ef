#!/usr/bin/env bash
# Session 3 lease: the CUDA tests on the new binaries (.gpubin/bins.tar.xz), then the dense serve of the old
# binaries (.gpubin/old.tar.xz, the commit before the change) against the new ones (heuristic GEMMs, and with
# CLEANGATE_GEMM_TUNE=1: L2-flushed tuning) in one lease, then the per-kernel profile of one new dense serve
# and a short rollout (stage timings per session).
#   run(command="bash benches/gpu/s3b.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s3b
t0=$(date +%s)
gpu_tests
echo "tests took $(( $(date +%s) - t0 )) s"
serve() { # label, binary dir, extra env
  local label=$1 dir=$2; shift 2
  env "$@" timeout 100 "$dir/oft_serve_gpu" --runs "${RUNS:-30}" --warmup 3 > "$OUT/serve_$label.log" 2>&1
  echo "---- $label (rc $?)"; grep -vE "loading .*%" "$OUT/serve_$label.log" | head -14
}
[ -d "$BIN/old" ] && serve old "$BIN/old"
serve new "$BIN"
serve new_tuned "$BIN" CLEANGATE_GEMM_TUNE=1
echo "serves done at $(( $(date +%s) - t0 )) s"
echo "==== profile"
OUT="$OUT" PROFILE_TIMEOUT="${PROFILE_TIMEOUT:-150}" bash benches/gpu/profile.sh
echo "profile done at $(( $(date +%s) - t0 )) s"
echo "==== rollout_gpu (short)"
gpu_rollout 100 170
echo "rc:$rcs total $(( $(date +%s) - t0 )) s"
