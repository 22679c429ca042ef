#!/usr/bin/env bash
# Session 17, third call, on the machine s17b.sh left warm (bins.tar.xz: the FL_BASE_TILES binaries): the
# skip_mechanisms and refresh_engine CUDA tests, then issue 7's five arms in rollout (W = 400 ms, 150 chunks per
# controller, two controllers: 300 serves an arm, episodes of 50, the first serve of each discarded).
# CLEANGATE_VISION_TUNE as the caller sets it (s17b's verdict). Logs into $OUT/s17c.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=420 bash benches/gpu/s17c.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
BACK="${OUT:-/tmp/s17c_back}"
mkdir -p "$BACK"
export OUT=/tmp/s17c_work
exec > >(tee "$BACK/stdout.txt") 2>&1
trap 'tar cJf "$BACK/s17c.tar.xz" -C "$OUT" . 2>/dev/null; echo "packed $(du -h "$BACK/s17c.tar.xz" | cut -f1)"' EXIT
gpu_setup s17c
echo "CLEANGATE_VISION_TUNE=${CLEANGATE_VISION_TUNE:-unset}"
gpu_tests_sparse
gpu_clock_start
if [ "$(cap_left)" -gt 330 ]; then
  CHUNKS=150 gpu_rollout_arms
else
  echo "---- rollout skipped: $(cap_left) s left"
fi
gpu_clock_summary
echo "rc:$rcs total $(el) s"
