#!/usr/bin/env bash
# Session 27 (H100): our accumulating GEMM (kernels/src/cuda/acc_gemm.rs, kernels/cuda/gemm_hopper.cu: TMA, wgmma,
# cluster split-K) on a card for the first time.
#   1. kernels_tests' acc_gemm cases with CLEANGATE_CUDA_TESTS=1 (f64 reference, every width and split, NaN rows
#      past the edges, a canary after y);
#   2. the acc_gemm example: every configuration against cuBLASLt's accumulating GEMM, then the o / down shapes at
#      56, 145, 375, 605 rows timed against cuBLASLt's pick (graphs of 20 launches, weights rotated past the L2);
#   3. only if both passed (the core CUDA tests after the first round): issue 6/7's target arms with the kernel in the accumulating GEMMs' timing
#      (CLEANGATE_OWN_GEMM=1) against cuBLASLt alone (the default since session 27; these scripts ran with the kernel on
#      by default and CLEANGATE_OWN_GEMM=0 for cuBLASLt alone), alternated while the cap allows, and the tuning lines.
# Logs packed in $OUT/$S27_NAME.tar.xz (default s27c), printout $OUT/stdout.txt. (s27c itself printed the acc_gemm
# log's first 150 lines instead of its check summary and timing section.)
#   run(command="CAP=420 bash benches/gpu/s27c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
# S27_NAME: the label of the logs and the archive (s27d.sh runs this script as s27d).
name="${S27_NAME:-s27c}"
gpu_packed_out "$name"
gpu_setup "$name"
# A kernel that deadlocks (a barrier's phase never completing) would hang every later step: 90 s for the test (it
# takes seconds), and the example only if the test did not time out.
CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/kernels_tests" acc_gemm --test-threads 1 > "$OUT/kernels_acc_gemm.log" 2>&1
test_rc=$?
rcs="$rcs acc_test=$test_rc"
grep -E "^test |panicked|test result|note:|left:|right:|rel L2" "$OUT/kernels_acc_gemm.log" | head -20
if [ "$test_rc" != 124 ]; then
  timeout 150 "$BIN/acc_gemm" > "$OUT/acc_gemm.log" 2>&1
  rcs="$rcs acc_gemm=$?"
  grep -E "FAIL|^check:|^acc_gemm" "$OUT/acc_gemm.log"
  sed -n '/^---- time/,$p' "$OUT/acc_gemm.log"
fi
if [[ "$rcs" == *"acc_test=0 acc_gemm=0"* ]]; then
  for round in 1 2; do
    [ "$(cap_left)" -gt 40 ] && CLEANGATE_OWN_GEMM=1 SWEEP_TIMEOUT=45 gpu_sweep "own$round" "$BIN" "${TARGET_ARMS[@]}"
    [ "$(cap_left)" -gt 40 ] && SWEEP_TIMEOUT=45 gpu_sweep "cublas$round" "$BIN" "${TARGET_ARMS[@]}"
    # The CUDA tests whose graphs run the accumulating GEMMs (kernels, parity, cuda_graphs), with the kernel in.
    [ "$round" = 1 ] && [ "$(cap_left)" -gt 100 ] && gpu_tests_core
  done
  echo "---- accumulating GEMM tuning, own1"
  grep -E -A1 "Accumulate" "$OUT/sweep_own1.log" | head -24
fi
echo "rc:$rcs total $(el) s"
