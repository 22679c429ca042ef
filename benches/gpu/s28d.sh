#!/usr/bin/env bash
# Session 28 (H100; written after the session's device time was spent, not yet run): the accumulating GEMMs'
# finalists timed as graphs (blas::graph_finalists_default, CLEANGATE_ACC_GEMM_GRAPH=1; off by default, which is
# the L2-flushed single-run ranking alone). s28c's sweeps: the 375-row
# down-projection's two best candidates time within 1 % alone and the pick flips between processes; delete
# primary's LLM stage was 8.49-8.62 ms with one and 8.31-8.42 with the other. 1. the core CUDA tests (the new
# kernels test runs the graph stage on a 16 x 4096 x 4096 GEMM); 2. the target arms' sweep, on / off alternated
# while CAP allows, and the accumulating GEMMs' tuning lines with the graph stage's choices.
# 3. the same with CLEANGATE_GEMM_TUNE=1: every large GEMM (QKV, gate/up, the head's fc1) timed alone, then in graphs.
#   run(command="CAP=300 bash benches/gpu/s28d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s28d
gpu_setup s28d
CLEANGATE_ACC_GEMM_GRAPH=1 gpu_tests_core
grep -E "graph stage" "$OUT/kernels_tests.log" | head -3
# graph: the stage on the accumulating GEMMs; tuned: CLEANGATE_GEMM_TUNE=1 as well (QKV, gate/up and the head's fc1
# timed alone, then in graphs); alone: the default.
for round in 1 2; do
  [ "$(cap_left)" -gt 40 ] && CLEANGATE_ACC_GEMM_GRAPH=1 SWEEP_TIMEOUT=45 gpu_sweep "graph$round" "$BIN" "${TARGET_ARMS[@]}"
  [ "$(cap_left)" -gt 40 ] && SWEEP_TIMEOUT=45 gpu_sweep "alone$round" "$BIN" "${TARGET_ARMS[@]}"
  [ "$(cap_left)" -gt 40 ] && CLEANGATE_ACC_GEMM_GRAPH=1 CLEANGATE_GEMM_TUNE=1 SWEEP_TIMEOUT=45 gpu_sweep "tuned$round" "$BIN" "${TARGET_ARMS[@]}"
done
echo "---- GEMM tuning with the graph stage everywhere, tuned1"
grep -E -A1 "None|Bias|Accumulate" "$OUT/sweep_tuned1.log" | grep -E "graph:|×" | head -40
echo "---- accumulating GEMM tuning, graph1"
grep -E -A1 "Accumulate" "$OUT/sweep_graph1.log" | grep -v "^--" | head -30
# Which of cuBLASLt's 375-row o-projection candidates is the ≈ 20.5 µs one (two processes; the example prints its pick).
for i in 1 2; do
  [ "$(cap_left)" -gt 25 ] || break
  timeout 40 "$BIN/acc_gemm" --time-only --rows 375 > "$OUT/acc375_$i.log" 2>&1
  echo "---- acc_gemm --time-only --rows 375, process $i (rc $?)"; grep -iE "cublas|pick|375" "$OUT/acc375_$i.log" | head -8
done
echo "rc:$rcs total $(el) s"
