#!/usr/bin/env bash
# GPU machine, one lease: the CUDA tests touched by the graph work (kernels unit tests, graphs vs eager, skip
# invariants + capture counter, refresh engine), then the dense + sparse serve table (oft_serve_gpu --sweep),
# then the in-rollout refresh benchmark (rollout_gpu: 5 arms, W = 400 ms, 300 serves each).
#   run(command="bash benches/gpu/final.sh", carry=[".gpubin"])
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-/tmp/final_out}"
mkdir -p "$OUT"
BIN=.gpubin
[ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
export CLEANGATE_FIXTURES="$PWD/tests/fixtures"
echo "==== machine $(date -u +%FT%TZ)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
rcs=""
CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
for t in cuda_graphs skip_mechanisms refresh_engine; do
  CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 > "$OUT/$t.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/kernels_tests.log "$OUT"/cuda_graphs.log "$OUT"/skip_mechanisms.log \
  "$OUT"/refresh_engine.log | head -20
echo "==== oft_serve_gpu --sweep"
timeout "${BENCH_TIMEOUT:-130}" "$BIN/oft_serve_gpu" --runs "${RUNS:-20}" --warmup 3 --sweep > "$OUT/oft_serve_gpu.log" 2>&1
rcs="$rcs bench=$?"
grep -vE "loading .*%" "$OUT/oft_serve_gpu.log" | tail -32
echo "==== rollout_gpu"
timeout "${ROLLOUT_TIMEOUT:-380}" "$BIN/rollout_gpu" --chunks "${CHUNKS:-300}" --window-ms 400 --episode 50 \
  > "$OUT/rollout.log" 2>&1
rcs="$rcs rollout=$?"
grep -v "loading" "$OUT/rollout.log"
echo "rc:$rcs"
