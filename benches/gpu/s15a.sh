#!/usr/bin/env bash
# The deferred VLA-Pruner serve with its candidate rows fetched on the side stream (CLEANGATE_PRUNER_SIDE_ROWS=1,
# service/src/skip/candidate_rows.rs; session 14, never run on a GPU): skip_mechanisms with and without it (the
# deferred serve against choosing first, bit for bit; start_candidate_rows against candidate_rows), then the
# vp+refresh and delete-from-3 sweep rows alternating off / on / off / on (30 runs, 20 ms apart).
# Predicted (H200, session 14: vp+refresh LLM 8.86, serve 12.11; delete p=3 LLM 8.49): with the side rows
# vp+refresh LLM 8.5–8.65, serve 11.8–11.9; delete p=3 unchanged (it does not use the pruner).
# If the tests pass and the prediction holds, make side_rows_enabled() default on.
# First (session 15, ≈ 15 s): vit_gemms — both ViT backbones' GEMMs as one strided batch (DINOv2 zero-padded to
# SigLIP's widths) against today's two forked branches, per GEMM and as whole GEMM chains in CUDA graphs.
# Prediction: the batched chain beats the forked one only if batching lifts the per-GEMM efficiency from
# ≈ 320 TFLOP/s to ≥ 420 (it carries +25 % of DINOv2's FLOPs as padding); a gain under 0.2 ms would not pay for
# restructuring the embedding graph.
#   run(command="CAP=200 bash benches/gpu/s15a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s15a
if [ -x "$BIN/vit_gemms" ]; then
  timeout 60 "$BIN/vit_gemms" > "$OUT/vit_gemms.log" 2>&1
  rcs="$rcs vit_gemms=$?"
  cat "$OUT/vit_gemms.log"
fi
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" a_strided_batch > "$OUT/kernels_batch.log" 2>&1
rcs="$rcs kernels_batch=$?"
echo "kernels_tests a_strided_batch: $(grep -hE '^test result|panicked at' "$OUT/kernels_batch.log" | head -3)"
for side in 0 1; do
  env CLEANGATE_PRUNER_SIDE_ROWS=$side CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/skip_mechanisms_tests" --test-threads 1 \
    > "$OUT/skip_mechanisms_side$side.log" 2>&1
  rcs="$rcs skip_side$side=$?"
  echo "skip_mechanisms, CLEANGATE_PRUNER_SIDE_ROWS=$side: $(grep -hE '^test result|FAILED|panicked at' "$OUT/skip_mechanisms_side$side.log" | head -5)"
done
n=0
for side in 0 1 0 1; do
  left=$(( $(cap_left) - 5 ))
  [ "$left" -gt 35 ] || break
  n=$(( n + 1 ))
  t=$(( left > 60 ? 60 : left ))
  env CLEANGATE_PRUNER_SIDE_ROWS=$side timeout "$t" "$BIN/oft_serve_gpu" --runs 30 --warmup 3 --sweep --gap-ms 20 \
    --arm "vp+refresh r=0.9" --arm "delete primary r=0.9 p=3" > "$OUT/sweep_${n}_side$side.log" 2>&1
  rcs="$rcs sweep_${n}=$?"
  echo "---- sweep, CLEANGATE_PRUNER_SIDE_ROWS=$side (at $(el) s)"
  grep -E "^  (arm|vp|delete)" "$OUT/sweep_${n}_side$side.log"
done
echo "rc:$rcs total $(el) s"
