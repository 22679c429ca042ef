#!/usr/bin/env bash
# Session 23, second call (H100): why s23a's refresh_engine stress test failed with the wide search on, and the
# wide search over the plain GEMMs too. In order:
#   1. refresh_engine's tests with `CLEANGATE_ACC_GEMM_SEARCH=1` twice and without once (--nocapture: the random-
#      timing test now prints the worker's counts: finished, superseded, late, latency);
#   2. issue 6's sweep: the wide search of the accumulating GEMMs (acc) against the default (off), and with the
#      plain GEMMs widened as well (`CLEANGATE_GEMM_SEARCH_PLAIN=1`, QKV and gate/up; the vision search off in that
#      arm, since its in-graph search would walk every widened candidate: compare its llm column);
#   3. the per-shape tuning lines of the plain arm.
# Predicted: the plain GEMMs gain ≤ 0.1 ms (they ran at ≈ 735 TFLOP/s already). Logs in $OUT/s23b.tar.xz.
#   run(command="CAP=330 bash benches/gpu/s23b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s23b
gpu_setup s23b
CAP=${CAP:-330}
for run in wide_1 wide_2 off; do
  sw=1; [ "$run" = off ] && sw=0
  CLEANGATE_ACC_GEMM_SEARCH=$sw CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/refresh_engine_tests" --test-threads 1 --nocapture \
    > "$OUT/refresh_engine_$run.log" 2>&1
  rcs="$rcs refresh_$run=$?"
  echo "---- refresh_engine, search $sw ($run), at $(el) s"
  grep -hE "^test result|FAILED|panicked at|swaps seen|refresh of chunk" "$OUT/refresh_engine_$run.log" | head -8
done
gpu_clock_start
SWEEP_TIMEOUT=150 CLEANGATE_ACC_GEMM_SEARCH=1 gpu_sweep acc "$BIN" > /dev/null
gpu_sweep off "$BIN" > /dev/null
SWEEP_TIMEOUT=200 CLEANGATE_VISION_TUNE=0 CLEANGATE_ACC_GEMM_SEARCH=1 CLEANGATE_GEMM_SEARCH_PLAIN=1 gpu_sweep plain "$BIN" > /dev/null
for f in acc off plain; do
  grep -E "^  (dense|vc\+refresh|vp\+refresh|delete primary r=0.9 |reuse primary r=0.9 |delete all r=0.9 |reuse all r=0.9 )" \
    "$OUT/sweep_$f.log" | sed "s/^/  $f: /"
done
grep -E "GEMM tuning|  None |sum over" "$OUT/sweep_plain.log" | head -30
gpu_clock_summary
echo "rc:$rcs total $(el) s"
