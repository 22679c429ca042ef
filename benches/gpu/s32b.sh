#!/usr/bin/env bash
# Session 32 (H100): s32a's old (session 31) and new binaries with the in-graph vision search on (the service's
# default), alternated twice: the target arms, one process each. (s32a ran its old / new pairs with the search off.)
#   run(command="bash benches/gpu/s32b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s32b > /dev/null
for v in old new old2 new2; do
  bin="$BIN"; [ "${v#old}" != "$v" ] && bin="$BIN/old"
  SWEEP_TIMEOUT=90 gpu_sweep "$v" "$bin" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v (vision search on)"
  grep -E "cleangate: vision stage|^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
