#!/usr/bin/env bash
# Session 3, final lease (one call: a cold start costs minutes of the budget): the CUDA tests on the new
# binaries (.gpubin/bins.tar.xz), with OLD=1 the dense serve of the session's starting binaries
# (.gpubin/old.tar.xz) as a same-lease baseline, the new dense serve + sparse sweep (oft_serve_gpu --sweep,
# dense in the same process), then rollout_gpu (5 arms, W = 400 ms, 300 serves per arm over two sessions).
#   run(command="bash benches/gpu/s3c.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s3c
t0=$(date +%s)
gpu_tests
echo "tests done at $(( $(date +%s) - t0 )) s"
if [ -d "$BIN/old" ] && [ "${OLD:-0}" = 1 ]; then
  timeout 100 "$BIN/old/oft_serve_gpu" --runs 30 --warmup 3 > "$OUT/serve_old.log" 2>&1
  echo "---- old binaries, dense (rc $?)"; grep -vE "loading .*%" "$OUT/serve_old.log" | head -12
fi
timeout 150 "$BIN/oft_serve_gpu" --runs "${RUNS:-20}" --warmup 3 --sweep > "$OUT/serve_new.log" 2>&1
rcs="$rcs bench=$?"
echo "---- new binaries, dense + sweep"; grep -vE "loading .*%" "$OUT/serve_new.log" | head -40
echo "serves done at $(( $(date +%s) - t0 )) s"
# The refresh arms first: a run cut short by the device budget still returns the arms it finished.
gpu_rollout 300 360 --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}"
echo "rc:$rcs total $(( $(date +%s) - t0 )) s"
