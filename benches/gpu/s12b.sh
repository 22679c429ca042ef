#!/usr/bin/env bash
# Session 12 (replaces s11b.sh): the CUDA tests of sessions 11–12's code, the flash table's split rows, then dense
# serves comparing the vision stage's two switches, one process each, --gap-ms 20:
#   equal  — as measured so far;
#   side   — CLEANGATE_BRANCH_PRIORITY=side: SigLIP's branch of the embedding graph one stream priority above
#            DINOv2's (predicted vision 3.0 → 2.6–2.8 ms; DINOv2 first no better than equal, so not run);
#   vsplit — CLEANGATE_VISION_SPLITS=2: the ViTs' attention split-KV 2 ways + a combine (predicted: each
#            launch 17 → ≈ 11 µs by the table's dino / siglip split2 rows, vision −0.1 to −0.2 ms).
# Tests: kernels (incl. split-KV over two sequences, the ViT launch), parity CUDA, cuda_graphs (graph against
# op by op) plain, with side, and with CLEANGATE_VISION_SPLITS=2; skip_mechanisms (incl. the host crop
# against the graph's), refresh_engine.
#   run(command="CAP=230 bash benches/gpu/s12b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s12b
gpu_tests_core
for mode in side vsplit; do
  case $mode in side) e=CLEANGATE_BRANCH_PRIORITY=side ;; vsplit) e=CLEANGATE_VISION_SPLITS=2 ;; esac
  env $e CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/cuda_graphs_tests" --test-threads 1 > "$OUT/cuda_graphs_$mode.log" 2>&1
  rcs="$rcs cuda_graphs_$mode=$?"
  echo "cuda_graphs, $e: $(grep -E '^test result' "$OUT/cuda_graphs_$mode.log")"
done
gpu_tests_sparse
gpu_flash_table "v8|default|split[234]"
gpu_clock_start
for mode in ${MODES:-equal side vsplit equal side vsplit}; do
  [ "$(cap_left)" -gt 30 ] || break
  n=$(( ${n:-0} + 1 ))
  case $mode in equal) e=CLEANGATE_BRANCH_PRIORITY=equal ;; side) e=CLEANGATE_BRANCH_PRIORITY=side ;;
    vsplit) e=CLEANGATE_VISION_SPLITS=2 ;; *) e=CLEANGATE_BRANCH_PRIORITY=$mode ;; esac
  gpu_mark "dense_$mode"
  env $e timeout 60 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 > "$OUT/serve_${n}_$mode.log" 2>&1
  echo "---- dense, $e, --gap-ms 20 (rc $?) at $(el) s"
  grep -E "^  (vision|llm|head|serve) " "$OUT/serve_${n}_$mode.log"
done
gpu_clock_summary
for mode in equal side vsplit; do
  v=$(cat "$OUT"/serve_*_"$mode".log 2>/dev/null | awk '/^  vision /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  w=$(cat "$OUT"/serve_*_"$mode".log 2>/dev/null | awk '/^  serve /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  echo "mean p50, $mode: vision ${v:-none}, serve ${w:-none}"
done
echo "rc:$rcs total $(el) s"
