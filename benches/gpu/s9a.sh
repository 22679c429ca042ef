#!/usr/bin/env bash
# Session 9, second call: the CUDA tests of the current binaries (session 8's review mends had not run on a
# GPU), then s8a.sh's GEMM question in one process each: do the small-M shapes (vision M = 512 / 522, the
# sparse LLM's 375 / 145 rows) have faster cuBLASLt algorithms than the heuristic's first pick? Dense serve +
# sparse sweep with CLEANGATE_GEMM_TUNE=0, then =1 (each shape's top candidates timed after an L2 flush),
# and the tuning records (heuristic vs best per shape). Each step only with its time left under CAP.
#   run(command="CAP=330 bash benches/gpu/s9a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s9a
for tune in 0 1; do
  t=$(( $(cap_left) - 5 )); [ "$t" -gt 110 ] && t=110; [ "$t" -gt 60 ] || break
  CLEANGATE_GEMM_TUNE=$tune timeout "$t" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/sweep_tune$tune.log" 2>&1
  echo "---- CLEANGATE_GEMM_TUNE=$tune, dense + sweep (rc $?) at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (dense|reuse|delete) " "$OUT/sweep_tune$tune.log" | head -24
done
echo "---- tuning records (t × k × n, epilogue, candidates, heuristic ms, best ms (rank))"
grep -E "^    +[0-9]+ ×|sum over shapes" "$OUT/sweep_tune1.log" 2>/dev/null | head -50
[ "$(cap_left)" -gt 50 ] && gpu_tests_core
echo "rc:$rcs total $(el) s"
