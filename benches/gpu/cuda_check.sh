#!/usr/bin/env bash
# GPU machine: CUDA-vs-CPU check of every op, the kernels crate's unit tests on CUDA, NVRTC compile and
# cache-hit times, and the OFT LLM GEMM shapes (M = 605) in bf16 through cuBLASLt. Runs release binaries
# built elsewhere (benches/gpu/prep_cuda_check.sh puts them in .gpubin/); needs no Rust toolchain.
# Writes full logs to $OUT (when set) and prints a short summary last.
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-/tmp/cuda_check_out}"
mkdir -p "$OUT"
BIN=.gpubin
[ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
echo "==== machine"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv 2>&1 | head -5
echo "==== toolkit"
command -v nvcc && nvcc --version | tail -2
for d in "${CUDA_HOME:-/nonexistent}/include" /usr/local/cuda/include; do
  [ -f "$d/cuda_bf16.h" ] && echo "cuda_bf16.h in $d"
done
ldconfig -p | grep -E 'libnvrtc\.so|libcublasLt\.so|libcuda\.so' | head -6
# A fresh kernel cache, so the first start compiles and the second reads the cache.
export XDG_CACHE_HOME="$(mktemp -d)"
echo "==== cuda_check (first start: empty cache)"
timeout 240 "$BIN/cuda_check" --bench 2>&1 | tee "$OUT/cuda_check.log"
check_rc=${PIPESTATUS[0]}
echo "==== kernels unit tests on CUDA (CLEANGATE_CUDA_TESTS=1)"
CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
tests_rc=$?
grep -E "^test result|FAILED|panicked|failures:" "$OUT/kernels_tests.log" | head -30
grep -c "not implemented on" "$OUT/kernels_tests.log" | sed 's/^/ops skipped on CUDA (notes): /'
grep "not implemented on" "$OUT/kernels_tests.log" | sort | uniq -c | head -10
echo "==== summary"
grep -A200 "==== summary" "$OUT/cuda_check.log" | tail -n +2
echo "cuda_check rc=$check_rc  kernels_tests rc=$tests_rc"
[ "$check_rc" = 0 ] && [ "$tests_rc" = 0 ]
