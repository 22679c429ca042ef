#!/usr/bin/env bash
# Session 24, fifth call (H100, the lease of s24c/s24d): short rollouts (vc+refresh, vp+refresh, dense; 100 serves an
# arm) with 23542c9's binaries (old.tar.xz) and this commit's, alternated: old, new, old, new.
#   run(command="CAP=330 bash benches/gpu/s24e.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s24e
gpu_setup s24e
short() {  # LABEL BIN
  gpu_mark "rollout $1"
  timeout 110 "$2/rollout_gpu" --chunks 100 --window-ms 400 --episode 50 --arms vc+refresh,vp+refresh,dense \
    --contention-chunks 0 > "$OUT/rollout_$1.log" 2>&1
  rcs="$rcs rollout_$1=$?"
  echo "---- rollout $1 at $(el) s"; grep -E "^  (vc|vp|dense)|A \(.*stage p50" "$OUT/rollout_$1.log"
}
for r in 1 2; do
  [ "$(cap_left)" -gt 90 ] && short "old$r" "$BIN/old"
  [ "$(cap_left)" -gt 90 ] && short "new$r" "$BIN"
done
echo "rc:$rcs total $(el) s"
