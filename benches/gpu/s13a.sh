#!/usr/bin/env bash
# Session 13: the captured action head (gpu_head.rs) and session 12's deferred VLA-Pruner gate, first GPU run.
# Tests: cuda_graphs (incl. the head graph against the op-by-op head, bit for bit), skip_mechanisms (the deferred
# serve against choosing first, bit for bit), refresh_engine. Then dense serves, one process each, --gap-ms 20,
# head graph on / off (CLEANGATE_HEAD_GRAPH=0, the op-by-op head) alternated twice, the vision GEMMs chosen for
# 66 / 100 SMs or SigLIP 76 + DINOv2 56 (CLEANGATE_VISION_SM_TARGET; the ViT branches share the GPU), both ViTs on one stream
# (CLEANGATE_VISION_SERIAL=1: how much the forked branches overlap), and the sweep rows.
# Predicted: head stage 0.36–0.43 ms (H200; 0.27 H100) → 0.12–0.18, serve p50 −0.2 ms on every arm;
# vp+refresh LLM 9.43 → 8.7–8.8 (the deferred gate; H200); SM target 66: vision 3.0 → 2.3–2.7 if the branches
# barely overlap because each GEMM is sized for all SMs, no change if they already share the SMs.
#   run(command="CAP=330 bash benches/gpu/s13a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s13a
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/cuda_graphs_tests" --test-threads 1 > "$OUT/cuda_graphs_tests.log" 2>&1
rcs="$rcs cuda_graphs=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/cuda_graphs_tests.log" | head
gpu_tests_sparse
env CLEANGATE_VISION_SM_TARGET=66 CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/cuda_graphs_tests" --test-threads 1 \
  embedding > "$OUT/cuda_graphs_sm66.log" 2>&1
rcs="$rcs cuda_graphs_sm66=$?"
echo "cuda_graphs embedding, CLEANGATE_VISION_SM_TARGET=66: $(grep -E '^test result' "$OUT/cuda_graphs_sm66.log")"
dense_modes() {
  local mode e
  for mode in "$@"; do
    [ "$(cap_left)" -gt 25 ] || break
    n=$(( ${n:-0} + 1 ))
    case $mode in on) e=CLEANGATE_HEAD_GRAPH=1 ;; off) e=CLEANGATE_HEAD_GRAPH=0 ;; sm*) e=CLEANGATE_VISION_SM_TARGET=${mode#sm} ;;
      serial) e=CLEANGATE_VISION_SERIAL=1 ;; esac
    env $e timeout 40 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 > "$OUT/serve_${n}_$mode.log" 2>&1
    echo "---- dense, $e, --gap-ms 20 (rc $?) at $(el) s"
    grep -E "^  (vision|llm|head|serve) " "$OUT/serve_${n}_$mode.log"
  done
}
dense_modes on off sm66 serial
left=$(( $(cap_left) - 5 ))
if [ "$left" -gt 40 ]; then
  t=$(( left > 90 ? 90 : left ))
  timeout "$t" "$BIN/oft_serve_gpu" --runs 30 --warmup 3 --sweep --gap-ms 20 \
    --arm dense --arm "delete primary r=0.9" --arm "delete primary r=0.9 p=3" --arm "vp+refresh r=0.9" \
    --arm "vc+refresh r=0.9" --arm "delete all r=0.9" > "$OUT/sweep.log" 2>&1
  rcs="$rcs sweep=$?"
  grep -E "^  (serve) |^  (arm|reuse|delete|vp|vc|dense)" "$OUT/sweep.log"
fi
dense_modes ${MODES:-on off sm66 sm76,56 sm100 serial}
for mode in on off sm66 sm76,56 serial sm100; do
  f=$(ls "$OUT"/serve_*_"$mode".log 2>/dev/null) || continue
  v=$(cat $f | awk '/^  vision /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  h=$(cat $f | awk '/^  head /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  w=$(cat $f | awk '/^  serve /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  echo "mean p50, $mode: vision ${v:-none}, head ${h:-none}, serve ${w:-none}"
done
echo "rc:$rcs total $(el) s"
