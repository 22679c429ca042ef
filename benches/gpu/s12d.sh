#!/usr/bin/env bash
# Session 12, after s12c.sh: the deferred VLA-Pruner gate (vp+refresh chooses its kept set while the decoder's
# first 3 layers run as their own graph). CUDA tests first (skip_mechanisms: the deferred serve against choosing
# first, bitwise; cuda_graphs; refresh_engine), then s12c's sweep rows. Predicted (H200, s12c: vp+refresh LLM
# 9.43 ms against 8.68 for delete from layer 3 with the attention gate, gate host time 3.12 ms of which ≈ 2.96 is
# the wait for the vision stage): vp+refresh LLM ≈ 8.7–8.8, serve p50 12.81 → ≈ 12.1; the other rows unchanged.
#   run(command="CAP=150 bash benches/gpu/s12d.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s12d
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/cuda_graphs_tests" --test-threads 1 > "$OUT/cuda_graphs_tests.log" 2>&1
rcs="$rcs cuda_graphs=$?"
gpu_tests_sparse
grep -hE "^test result" "$OUT/cuda_graphs_tests.log"
timeout $(( $(cap_left) - 5 )) "$BIN/oft_serve_gpu" --runs 30 --warmup 3 --sweep --gap-ms 20 \
  --arm "delete primary r=0.9 p=3" --arm "vp+refresh r=0.9" --arm "vc+refresh r=0.9" > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
grep -E "^  (serve) |^  (arm|reuse|delete|vp|vc)" "$OUT/sweep.log"
echo "rc:$rcs total $(el) s"
