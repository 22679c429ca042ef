#!/usr/bin/env bash
# Session 23, first call (H100): the wide search of the accumulating GEMMs (`CLEANGATE_ACC_GEMM_SEARCH=1`). The
# decoder's o- and down-projections (N = 4096) ran at ≈ 505 TFLOP/s in s22b's profile where QKV and gate/up ran at
# ≈ 735; the heuristic's own candidates were no faster. With the switch each accumulating shape is timed alone
# (L2 flushed, scratch output) over the heuristic's candidates, split-K copies (2 / 3 / 4) of its first four
# and cuBLASLt's enumerated algorithms by tile and split, and the fastest is kept if its product matches. In order:
#   1. the kernels matmul tests on the card (the new one: every wide candidate of an accumulating GEMM adds
#      x·Wᵀ into y exactly once);
#   2. issue 6's sweep, search on / off alternated twice (one process each), with the per-shape tuning lines;
#   3. the cuda_graphs, skip_mechanisms and refresh_engine CUDA tests with the switch on;
#   4. vc+refresh in rollout, 150 serves, on / off alternated while CAP allows.
# Predicted: if a split-K or other tile runs these GEMMs near the other GEMMs' rate, LLM −0.3 to −0.9 ms at 375 rows
# and more at 145 (both views); if none does, ±0.05 ms. Logs packed in $OUT/s23a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=420 bash benches/gpu/s23a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s23a
gpu_setup s23a
CAP=${CAP:-420}
CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/kernels_tests" --test-threads 2 matmul --nocapture > "$OUT/kernels_matmul_tests.log" 2>&1
rcs="$rcs kernels_matmul=$?"
grep -hE "^test result|FAILED|panicked at|wide search:" "$OUT/kernels_matmul_tests.log" | head
gpu_clock_start
SWEEP_TIMEOUT=150 CLEANGATE_ACC_GEMM_SEARCH=1 gpu_sweep wide_1 "$BIN" > /dev/null
grep -E "GEMM tuning|Accumulate|sum over" "$OUT/sweep_wide_1.log" | head -40
gpu_sweep acc_1 "$BIN" > /dev/null
SWEEP_TIMEOUT=150 CLEANGATE_ACC_GEMM_SEARCH=1 gpu_sweep wide_2 "$BIN" > /dev/null
gpu_sweep acc_2 "$BIN" > /dev/null
for f in wide_1 acc_1 wide_2 acc_2; do
  grep -E "^  (dense|vc\+refresh|vp\+refresh|delete primary r=0.9 |reuse primary r=0.9 |delete all r=0.9 |reuse all r=0.9 )" \
    "$OUT/sweep_$f.log" | sed "s/^/  $f: /"
done
echo "---- CUDA tests with the wide search on, at $(el) s"
for t in cuda_graphs skip_mechanisms refresh_engine; do
  CLEANGATE_ACC_GEMM_SEARCH=1 CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 > "$OUT/${t}_tests.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/{cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head
for round in 1 2; do
  [ "$(cap_left)" -gt 95 ] || break
  gpu_rollout_short "wide_$round" "$BIN" 150 vc+refresh CLEANGATE_ACC_GEMM_SEARCH=1
  gpu_rollout_short "acc_$round" "$BIN" 150 vc+refresh
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
