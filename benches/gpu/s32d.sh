#!/usr/bin/env bash
# Session 32 (H100): the target arms twice more on s32c's binaries (7bb8c57), the vision search on, one process each.
#   run(command="bash benches/gpu/s32d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s32d > /dev/null
for v in a b; do
  SWEEP_TIMEOUT=80 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v"; grep -E "cleangate: vision stage|^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
