#!/usr/bin/env bash
# Sourced by the GPU scripts (final.sh, s3b.sh, s3c.sh): the shared preamble and the CUDA test run.
#   gpu_setup NAME  — cd to the repo root, OUT (default /tmp/NAME_out), BIN=.gpubin with bins.tar.xz (and
#                     old.tar.xz into $BIN/old) extracted, CLEANGATE_FIXTURES, the card's name printed.
#   gpu_tests       — kernels unit tests and the service test binaries whose CUDA bodies the graph work
#                     touches (parity, cuda_graphs, skip_mechanisms, refresh_engine) with CLEANGATE_CUDA_TESTS=1;
#                     logs in $OUT/*_tests.log, the result lines printed; appends "name=rc" to $rcs.
#   gpu_rollout CHUNKS TIMEOUT [ARGS] — rollout_gpu (W = 400 ms, episodes of 50) with $CHUNKS / $ROLLOUT_TIMEOUT
#                     overriding the defaults given; log in $OUT/rollout.log, printed; appends rollout=rc.
gpu_setup() {
  cd "$(dirname "${BASH_SOURCE[0]}")/../.." || return 1
  OUT="${OUT:-/tmp/$1_out}"
  mkdir -p "$OUT"
  BIN=.gpubin
  [ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
  if [ -f "$BIN/old.tar.xz" ]; then mkdir -p "$BIN/old" && tar xJf "$BIN/old.tar.xz" -C "$BIN/old"; fi
  export CLEANGATE_FIXTURES="$PWD/tests/fixtures"
  echo "==== machine $(date -u +%FT%TZ)"
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader
  rcs=""
}

gpu_tests() {
  CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
  rcs="$rcs kernels=$?"
  local t
  for t in parity cuda_graphs skip_mechanisms refresh_engine; do
    # parity: the CUDA cases only (the CLI case needs the cleangate binary, which the scripts do not carry).
    local filter=""
    [ "$t" = parity ] && filter=parity_cuda
    CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 $filter > "$OUT/${t}_tests.log" 2>&1
    rcs="$rcs $t=$?"
  done
  grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log | head -20
}

gpu_rollout() {
  local chunks=$1 limit=$2
  shift 2
  timeout "${ROLLOUT_TIMEOUT:-$limit}" "$BIN/rollout_gpu" --chunks "${CHUNKS:-$chunks}" --window-ms 400 --episode 50 \
    "$@" > "$OUT/rollout.log" 2>&1
  rcs="$rcs rollout=$?"
  grep -v "loading" "$OUT/rollout.log"
}
