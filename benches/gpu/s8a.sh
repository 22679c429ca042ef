#!/usr/bin/env bash
# Written in session 7 for the next session's first call (session 7 had no device time left to run it).
# Two questions, each answered within this one call:
# 1. Does spacing the serves change the dense numbers? The in-rollout harness (serves 200 ms apart) measured
#    the dense arm at 15.89 ms p50 (LLM stage 12.29) on the H100 where oft_serve_gpu, back to back, gave 16.43
#    (LLM 12.96) for the same binaries; the suspect is the SM clock under sustained GEMM load. Runs
#    oft_serve_gpu and the PyTorch baseline at --gap-ms 0 and 200, with the SM clock and power logged
#    (nvidia-smi every 100 ms) and summarised per phase.
# 2. Do the sparse shapes (M = 375, 145, … rows, where one wave of 128-row tiles leaves SMs idle) have faster
#    GEMM algorithms than the heuristic's first pick? The dense serve + sweep with CLEANGATE_GEMM_TUNE=0,
#    then =1 (each shape's top candidates timed after an L2 flush), and the tuning records of both the
#    warm-up's and the sweep's shapes.
# 0. First, the CUDA tests a kernel change touches (97ce21c's row-kernel helpers and v9 have not run on a GPU),
#    then the flash table: v9 (the lean loader as pointer steps, written in session 7 after the SASS) beside
#    v4 / v8 / the exported kernels, all checked against v1.
# 3. With time left under CAP: the per-kernel profile of one sparse serve (delete primary r = 0.9), to see
#    where the 375-row LLM's time goes.
#   run(command="CAP=560 bash benches/gpu/s8a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s8a
gpu_clock_start
gpu_tests_core
gpu_flash_table "v4|v8|v9|default"
for gap in 0 200; do
  gpu_dense_gap $gap 120
  gpu_torch_gap $gap 150
done
for tune in 0 1; do
  gpu_mark "sweep_tune$tune"
  CLEANGATE_GEMM_TUNE=$tune timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/sweep_tune$tune.log" 2>&1
  echo "---- CLEANGATE_GEMM_TUNE=$tune, dense + sweep (rc $?) at $(el) s"
  grep -E "^  serve |r=0\.9 |r=0\.5 |^  dense  " "$OUT/sweep_tune$tune.log"
done
echo "---- tuning records (t × k × n, epilogue, candidates, heuristic ms, best ms (rank))"
grep -E "^    +[0-9]+ ×|sum over shapes" "$OUT/sweep_tune1.log" | head -60
gpu_clock_summary
left=$(CAP=${CAP:-560} cap_left)
if [ "$left" -gt 90 ]; then
  echo "---- per-kernel profile of one delete primary r=0.9 serve (ncu, ${left} s left)"
  OUT="$OUT/profile_sparse" PROFILE_TIMEOUT=$(( left - 15 )) PROFILE_ARGS='--sweep --arm "delete primary r=0.9"' \
    bash benches/gpu/profile.sh 2>&1 | tail -36
fi
echo "total $(el) s"
