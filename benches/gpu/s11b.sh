#!/usr/bin/env bash
# Session 11: which vision branch the embedding graph runs first (CLEANGATE_BRANCH_PRIORITY: equal, side =
# SigLIP one priority level above DINOv2, main = the reverse; stream_priority.rs), after the CUDA tests.
# 1. kernels unit tests, parity CUDA, cuda_graphs (default: equal), cuda_graphs again with side and main (the
#    embedding graph with per-node priorities against the op-by-op path), skip_mechanisms, refresh_engine.
#    Then the flash table (split-KV rows with the 5 / 8-warp kernels; predicted: 145 + 460 split2 ≈ 0.025 ms
#    against v8's 0.045, since each block walks half the key tiles and 128 blocks still fit in one wave).
# 2. Dense serve, one process each, --gap-ms 20, in the order equal side main side equal ($MODES overrides).
# Predicted: with the longer chain (SigLIP: 26 blocks of width 1152 against DINOv2's 23 of 1024) first,
# vision 3.0 → 2.6–2.8 ms; with DINOv2 first, no better than equal. LLM and head unchanged.
#   run(command="CAP=210 bash benches/gpu/s11b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s11b
gpu_tests_core
for mode in side main; do
  CLEANGATE_BRANCH_PRIORITY=$mode CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/cuda_graphs_tests" --test-threads 1 \
    > "$OUT/cuda_graphs_$mode.log" 2>&1
  rcs="$rcs cuda_graphs_$mode=$?"
  echo "cuda_graphs, $mode: $(grep -E '^test result' "$OUT/cuda_graphs_$mode.log")"
done
gpu_tests_sparse
# Split-KV launches now take flash_kernel_for's kernel (5 / 8 warps) instead of the 4-warp one: the table's
# split2 / split3 rows against v8 at the decoder's shapes (145 + 460 and 375 + 230: the reuse serves).
gpu_flash_table "v8|default|split[234]"
gpu_clock_start
for mode in ${MODES:-equal side main side equal}; do
  [ "$(cap_left)" -gt 30 ] || break
  n=$(( ${n:-0} + 1 ))
  gpu_mark "dense_$mode"
  CLEANGATE_BRANCH_PRIORITY=$mode timeout 60 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 \
    > "$OUT/serve_${n}_$mode.log" 2>&1
  echo "---- dense, $mode, --gap-ms 20 (rc $?) at $(el) s"
  grep -E "^  (vision|llm|serve) " "$OUT/serve_${n}_$mode.log"
done
gpu_clock_summary
# The mean serve p50 per mode over its processes (the choice for the calls that follow).
for mode in equal side main; do
  v=$(cat "$OUT"/serve_*_"$mode".log 2>/dev/null | awk '/^  serve /{s+=$3; n++} END{if(n) printf "%.3f", s/n}')
  echo "serve p50 mean, $mode: ${v:-none}"
done
echo "rc:$rcs total $(el) s"
