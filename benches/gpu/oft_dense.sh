#!/usr/bin/env bash
# GPU machine: the OFT forward on CUDA. (1) the parity fixture on CUDA in f32 (≤ 1e-4 rel L2 at every tap)
# and bf16 (≤ 3e-2), plus the CPU parity test for reference; (2) the copy ops' unit tests on CUDA; (3) the
# dense serve benchmark of synthetic:oft-7b in bf16 (2 views, 34 prompt tokens): p50/p95/p99 of vision,
# llm, head, total and achieved TFLOP/s. Runs release binaries built elsewhere
# (benches/gpu/prep_cuda_check.sh puts them in .gpubin/); needs no Rust toolchain:
#   run(command="bash benches/gpu/oft_dense.sh", carry=[".gpubin"])
# Full logs go to $OUT; a short summary is printed last. RUNS / WARMUP / MODEL override the bench.
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup oft_dense
export CLEANGATE_CUDA_TESTS=1
for b in parity_tests kernels_tests oft_serve_gpu; do
  [ -x "$BIN/$b" ] || { echo "missing $BIN/$b: run benches/gpu/prep_cuda_check.sh on the build machine" >&2; exit 2; }
done

echo "==== parity on CUDA (f32 ≤ 1e-4, bf16 ≤ 3e-2) and on the CPU"
timeout 300 "$BIN/parity_tests" --test-threads 1 --nocapture parity_cuda_f32 parity_cuda_bf16 parity_all_taps \
  > "$OUT/parity.log" 2>&1
parity_rc=$?
grep -E "parity \[|^test |test result|panicked|Error|error" "$OUT/parity.log" | head -60

echo "==== copy ops on CUDA (kernels unit tests, filter: copy::)"
timeout 120 "$BIN/kernels_tests" --test-threads 4 copy:: > "$OUT/copy_tests.log" 2>&1
copy_rc=$?
grep -E "^test |test result|panicked|not implemented on" "$OUT/copy_tests.log" | head -20

echo "==== dense serve benchmark (${MODEL:-synthetic:oft-7b}, bf16)"
timeout 420 "$BIN/oft_serve_gpu" --model "${MODEL:-synthetic:oft-7b}" --dtype bf16 \
  --runs "${RUNS:-30}" --warmup "${WARMUP:-3}" > "$OUT/oft_serve_gpu.log" 2>&1
bench_rc=$?
grep -vE "loading .*%" "$OUT/oft_serve_gpu.log" | tail -20
grep -E "loading .*100%" "$OUT/oft_serve_gpu.log" | tail -1

echo "==== summary"
grep -E "parity \[cuda" "$OUT/parity.log"
grep -E "test result" "$OUT/parity.log" "$OUT/copy_tests.log"
grep -E "total|achieved" "$OUT/oft_serve_gpu.log"
echo "parity rc=$parity_rc  copy_tests rc=$copy_rc  oft_serve_gpu rc=$bench_rc"
[ "$parity_rc" = 0 ] && [ "$copy_rc" = 0 ] && [ "$bench_rc" = 0 ]
