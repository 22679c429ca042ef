#!/usr/bin/env bash
# GPU machine, one lease: the CUDA tests touched by the graph work (kernels unit tests, graphs vs eager, skip
# invariants + capture counter, refresh engine), then the dense + sparse serve table (oft_serve_gpu --sweep),
# then the in-rollout refresh benchmark (rollout_gpu: 5 arms, W = 400 ms, 300 serves each).
#   run(command="bash benches/gpu/final.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup final
gpu_tests
echo "==== oft_serve_gpu --sweep"
timeout "${BENCH_TIMEOUT:-130}" "$BIN/oft_serve_gpu" --runs "${RUNS:-20}" --warmup 3 --sweep > "$OUT/oft_serve_gpu.log" 2>&1
rcs="$rcs bench=$?"
grep -vE "loading .*%" "$OUT/oft_serve_gpu.log" | tail -32
echo "==== rollout_gpu"
gpu_rollout 300 380
echo "rc:$rcs"
