#!/usr/bin/env bash
# Session 5, first call: the CUDA tests on the current binaries (.gpubin/bins.tar.xz), the dense serve and the
# sparse sweep (oft_serve_gpu --sweep), the PyTorch baseline on the same card, then, with the time left, the
# per-kernel profile of one dense serve (profile.sh: ncu) — where the time goes now, for the next commits.
# CAP bounds the whole call (the device tool cuts at 600 s).
#   run(command="CAP=560 bash benches/gpu/s5a.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s5a
gpu_tests
echo "tests done at $(el) s"
timeout 150 "$BIN/oft_serve_gpu" --runs "${RUNS:-20}" --warmup 3 --sweep > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- dense + sweep"; grep -vE "loading .*%" "$OUT/sweep.log" | tail -32
echo "serves done at $(el) s"
[ "${SKIP_TORCH:-0}" = 1 ] || gpu_torch
gpu_profile "${CAP:-560}"
echo "rc:$rcs total $(el) s"
