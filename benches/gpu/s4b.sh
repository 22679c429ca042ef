#!/usr/bin/env bash
# Session 4, last call (little device time left): the kernels' CUDA unit tests and the dense serve + sparse
# sweep of the final binaries (flash default = configuration v2, 3 blocks per SM; split-KV off at the OFT
# shapes), in one process.
#   run(command="bash benches/gpu/s4b.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s4b
t0=$(date +%s)
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
echo "kernels tests rc $?: $(grep -E '^test result' "$OUT/kernels_tests.log")"
timeout "${SWEEP_TIMEOUT:-130}" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/sweep.log" 2>&1
echo "---- dense + sweep (rc $?)"; grep -vE "loading .*%" "$OUT/sweep.log" | tail -32
echo "total $(( $(date +%s) - t0 )) s"
