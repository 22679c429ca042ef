#!/usr/bin/env bash
# Session 14 (supersedes s13a.sh, which never ran): first GPU run of sessions 12–14.
# Tests: kernels unit tests, CUDA parity and cuda_graphs (every kernel now starts with griddepcontrol.wait; the
# head graph against the op-by-op head, bit for bit; the warm-up head check), the same cuda_graphs with
# CLEANGATE_PDL=1 (programmatic dependent launch in the three graphs), skip_mechanisms (session 12's deferred
# VLA-Pruner gate, bit for bit) and refresh_engine. Then dense serves, one process each, --gap-ms 20: default
# (head graph on), PDL, head graph off; the sweep rows; vision GEMMs for 66 SMs, both ViTs serial; the sweep
# rows with PDL; a second round of dense serves.
# Predicted (H200, session 12: vision 2.97, LLM 12.0, head 0.36–0.43): head graph on vs off −0.15 to −0.25 ms
# serve (head 0.12–0.18); PDL −0.12 to −0.25 ms serve (≈ 250 boundaries of ours after a kernel at 0.5–1 µs);
# serial ≈ forked + 0.3 if the ViT branches barely overlap; SM target 66: vision 2.3–2.7 if whole-GPU GEMMs keep
# the branches apart, else no change; vp+refresh LLM 9.43 → 8.7–8.8 (the deferred gate).
#   run(command="CAP=400 bash benches/gpu/s14a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s14a
gpu_tests_core
env CLEANGATE_PDL=1 CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/cuda_graphs_tests" --test-threads 1 \
  > "$OUT/cuda_graphs_pdl.log" 2>&1
rcs="$rcs cuda_graphs_pdl=$?"
echo "cuda_graphs, CLEANGATE_PDL=1: $(grep -hE '^test result|FAILED|panicked at' "$OUT/cuda_graphs_pdl.log" | head -5)"
gpu_tests_sparse
dense_modes() {
  local mode e
  for mode in "$@"; do
    [ "$(cap_left)" -gt 25 ] || break
    n=$(( ${n:-0} + 1 ))
    case $mode in on) e=CLEANGATE_HEAD_GRAPH=1 ;; off) e=CLEANGATE_HEAD_GRAPH=0 ;; pdl) e=CLEANGATE_PDL=1 ;;
      sm*) e=CLEANGATE_VISION_SM_TARGET=${mode#sm} ;; serial) e=CLEANGATE_VISION_SERIAL=1 ;; esac
    env $e timeout 40 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 > "$OUT/serve_${n}_$mode.log" 2>&1
    echo "---- dense, $e, --gap-ms 20 (rc $?) at $(el) s"
    grep -E "^  (vision|llm|head|serve) |warning|warm-up check" "$OUT/serve_${n}_$mode.log"
  done
}
dense_modes on pdl off
sweep() {
  local label=$1 left t
  shift
  left=$(( $(cap_left) - 5 ))
  [ "$left" -gt 40 ] || return 0
  t=$(( left > 90 ? 90 : left ))
  env "$@" timeout "$t" "$BIN/oft_serve_gpu" --runs 30 --warmup 3 --sweep --gap-ms 20 \
    --arm dense --arm "delete primary r=0.9" --arm "delete primary r=0.9 p=3" --arm "vp+refresh r=0.9" \
    --arm "vc+refresh r=0.9" --arm "delete all r=0.9" --arm "reuse primary r=0.9" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs sweep_$label=$?"
  echo "---- sweep, $label ($*)"
  grep -E "^  (serve) |^  (arm|reuse|delete|vp|vc|dense)" "$OUT/sweep_$label.log"
}
sweep default CLEANGATE_PDL=0
dense_modes sm66 serial
sweep pdl CLEANGATE_PDL=1
dense_modes ${MODES:-pdl on off serial sm66 sm76,56}
for mode in on pdl off sm66 sm76,56 serial; do
  f=$(ls "$OUT"/serve_*_"$mode".log 2>/dev/null) || continue
  v=$(cat $f | awk '/^  vision /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  l=$(cat $f | awk '/^  llm /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  h=$(cat $f | awk '/^  head +p50/{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  w=$(cat $f | awk '/^  serve /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  echo "mean p50, $mode: vision ${v:-none}, llm ${l:-none}, head ${h:-none}, serve ${w:-none}"
done
echo "rc:$rcs total $(el) s"
