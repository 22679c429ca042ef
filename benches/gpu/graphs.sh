#!/usr/bin/env bash
# GPU machine: the graph-captured CUDA forward. (1) tests with CLEANGATE_CUDA_TESTS=1: graphs vs the op-by-op
# CUDA path (cuda_graphs), the skip invariants and the capture counter (skip_mechanisms), the refresh engine
# on the refresh stream (refresh_engine), the parity fixture on CUDA (parity); (2) oft_serve_gpu --sweep:
# dense serve p50/p95/p99 + stage breakdown + TFLOP/s, and the sparse table (reuse/delete × r × views);
# (3) the PyTorch baseline on the same card in the same lease (unless SKIP_TORCH=1).
# Release binaries come from benches/gpu/prep_cuda_check.sh (carried in .gpubin/); no Rust toolchain needed:
#   run(command="bash benches/gpu/graphs.sh", carry=[".gpubin"])
# Full logs go to $OUT; a short summary is printed last. RUNS / WARMUP / MODEL override the bench.
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup graphs
export CLEANGATE_CUDA_TESTS=1
rcs=""
for t in cuda_graphs skip_mechanisms parity refresh_engine; do
  [ "${SKIP_TESTS:-0}" = 1 ] && break
  echo "==== $t (CUDA)"
  filter=""
  [ "$t" = parity ] && filter="parity_cuda"
  timeout "${TEST_TIMEOUT:-240}" "$BIN/${t}_tests" --test-threads 1 $filter > "$OUT/$t.log" 2>&1
  rc=$?
  rcs="$rcs $t=$rc"
  grep -E "^test |test result|panicked at|differs|assert" "$OUT/$t.log" | head -30
done

echo "==== oft_serve_gpu --sweep (${MODEL:-synthetic:oft-7b}, bf16)"
timeout "${BENCH_TIMEOUT:-400}" "$BIN/oft_serve_gpu" --model "${MODEL:-synthetic:oft-7b}" --dtype bf16 \
  --runs "${RUNS:-30}" --warmup "${WARMUP:-3}" ${SWEEP---sweep} > "$OUT/oft_serve_gpu.log" 2>&1
rcs="$rcs bench=$?"
grep -vE "loading .*%" "$OUT/oft_serve_gpu.log" | tail -45
grep -E "loading .*100%" "$OUT/oft_serve_gpu.log" | tail -1

if [ "${SKIP_TORCH:-0}" != 1 ]; then
  echo "==== PyTorch baseline (same card)"
  timeout 300 python3 benches/gpu/torch_baseline.py --iters 30 --json "$OUT/torch_baseline.json" > "$OUT/torch.log" 2>&1
  rcs="$rcs torch=$?"
  tail -15 "$OUT/torch.log"
fi
echo "==== summary"
echo "rc:$rcs"
