#!/usr/bin/env bash
# Session 15. Both ViT backbones as one zero-padded pair (service/src/model/gpu_vit_pair.rs, CLEANGATE_VISION_PAIRED,
# never run on a GPU) and session 14's side-stream candidate rows (CLEANGATE_PRUNER_SIDE_ROWS, never run on a GPU).
#  1. vit_gemms (≈ 15 s): the GEMM chains alone — forked branches (today) against one strided batch a block
#     (DINOv2 zero-padded to SigLIP's widths), per GEMM and as CUDA graphs. Bar: the batched chain must beat the
#     forked one by ≥ 0.2 ms for the pair to pay (it carries ≈ +25 % of DINOv2's FLOPs as padding).
#  2. CUDA tests: the strided batch against each problem alone; kernels, parity, cuda_graphs (the row-stride
#     LayerNorms everywhere, and the paired embedding against the op-by-op one).
#  3. Dense serve with `--vision-ab 3`: forked / paired alternating in one process, 20 runs a round, 20 ms apart.
#     Predicted (H100 or H200): vision 3.0 → 2.4–2.7 ms if the GEMM chain gains what (1) shows; else no change.
#  4. skip_mechanisms with CLEANGATE_PRUNER_SIDE_ROWS 0 and 1; then the vp+refresh and delete-from-3 sweep rows
#     alternating off / on / off / on (30 runs, 20 ms apart). Predicted (H200, session 14: vp+refresh LLM 8.86,
#     serve 12.11): with the side rows LLM 8.5–8.65, serve 11.8–11.9; delete p=3 unchanged.
#   run(command="CAP=300 bash benches/gpu/s15a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s15a
timeout 60 "$BIN/vit_gemms" > "$OUT/vit_gemms.log" 2>&1
rcs="$rcs vit_gemms=$?"
cat "$OUT/vit_gemms.log"
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" a_strided_batch > "$OUT/kernels_batch.log" 2>&1
rcs="$rcs kernels_batch=$?"
echo "kernels_tests a_strided_batch: $(grep -hE '^test result|panicked at' "$OUT/kernels_batch.log" | head -3)"
gpu_tests_core
echo "---- dense, vision A/B at $(el) s"
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 --vision-ab 3 > "$OUT/serve_ab.log" 2>&1
rcs="$rcs serve_ab=$?"
grep -E "^  (vision|llm|head|serve) |vision A/B|^  (layout|forked|paired|\(serve|\(the pair)|cannot run|error|Error" "$OUT/serve_ab.log"
for side in 0 1; do
  [ "$(cap_left)" -gt 60 ] || break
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
