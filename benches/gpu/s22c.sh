#!/usr/bin/env bash
# Session 22, last call (H100): the o- and down-projections without the accumulate epilogue (`CLEANGATE_RESID_SPLIT=1`:
# each writes its own output and the next norm adds it into x with add_rmsnorm). s22b's profile of one "delete primary
# r = 0.9" serve had the accumulating kernels at ≈ 500 TFLOP/s (o 24.9 µs, down 67.2 µs a layer at 375 rows) where
# QKV and gate/up ran at ≈ 735. In order:
#   1. the cuda_graphs, skip_mechanisms and refresh_engine CUDA tests with the switch on (graph against op by op);
#   2. issue 6's sweep, split on / off alternated twice (one process each);
#   3. vc+refresh in rollout, 150 serves, split on / off alternated while CAP allows.
# Predicted: if the plain GEMMs run as fast as QKV's and gate/up's, LLM −0.6 to −0.9 ms at 375 rows (the add_rmsnorm
# costs ≈ 1 µs more than the rmsnorm it replaces, twice a layer); if cuBLASLt's plain kernels for these shapes are
# no faster, +0.05 ms. Logs packed in $OUT/s22c.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=330 bash benches/gpu/s22c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s22c
gpu_setup s22c
for t in cuda_graphs skip_mechanisms refresh_engine; do
  CLEANGATE_RESID_SPLIT=1 CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 > "$OUT/${t}_tests.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log | head
gpu_clock_start
CLEANGATE_RESID_SPLIT=1 gpu_sweep split_1 "$BIN"
gpu_sweep acc_1 "$BIN" > /dev/null
CLEANGATE_RESID_SPLIT=1 gpu_sweep split_2 "$BIN" > /dev/null
gpu_sweep acc_2 "$BIN" > /dev/null
for f in split_1 acc_1 split_2 acc_2; do
  grep -E "^  (dense|vc\+refresh|vp\+refresh|delete primary r=0.9 |reuse primary r=0.9 |delete all r=0.9 |reuse all r=0.9 )" \
    "$OUT/sweep_$f.log" | sed "s/^/  $f: /"
done
# The plain GEMMs can be tuned (each shape's candidates timed alone at start-up); the accumulating ones never were.
if [ "$(cap_left)" -gt 120 ]; then
  CLEANGATE_RESID_SPLIT=1 CLEANGATE_GEMM_TUNE=1 gpu_sweep split_tune "$BIN" > /dev/null
  grep -E "^  (dense|vc\+refresh|delete primary r=0.9 |delete all r=0.9 )" "$OUT/sweep_split_tune.log" | sed "s/^/  split_tune: /"
fi
for round in 1 2; do
  [ "$(cap_left)" -gt 95 ] || break
  gpu_rollout_short "split_$round" "$BIN" 150 vc+refresh CLEANGATE_RESID_SPLIT=1
  gpu_rollout_short "acc_$round" "$BIN" 150 vc+refresh
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
