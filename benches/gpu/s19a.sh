#!/usr/bin/env bash
# Session 19's call, on the H100 (issues 6 and 7's tables). .gpubin: bins.tar.xz = this commit's binaries, whose
# flash kernels are session 16's again (FL_BASE_TILES and FL_AHEAD2 removed after s18a's H100 A/B showed no gain),
# with the vision stage's in-graph GEMM search on by default (in this call also over split-K copies of cuBLASLt's
# first pick, removed after it: none won); old.tar.xz = those of 194e343 (session 16's default: the same kernels, no search). In order:
#   1. core CUDA tests (cuda_graphs' vision_gemm_picks_keep_the_embedding sets every shape's last candidate, a
#      split-K one where cuBLASLt accepts it, against the op-by-op embedding);
#   2. issue 6's sweep with the new binaries, then the old (one process each, 20 runs 20 ms apart);
#   3. --tune-vision 3 (the search, its picks per shape, heuristic and tuned alternated three rounds);
#   4. issue 7's five arms in rollout, 300 serves an arm (if 420 s are left; else 150 if 220 are).
# Predicted, vision stage against the heuristic's picks: −0.1 ms from the search as in s18a, and −0.1 to −0.3 ms
# more if a split-K copy wins at fc2 (SigLIP 512 × 4304 → 1152, DINOv2 522 × 4096 → 1024: 16–36 tiles of 64–67
# k-steps on 132 SMs). LLM and head unchanged. Logs packed in $OUT/s19a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=580 bash benches/gpu/s19a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s19a
gpu_setup s19a
gpu_tests_core
gpu_clock_start
gpu_sweep new "$BIN"
[ -d "$BIN/old" ] && gpu_sweep old "$BIN/old"
if [ "$(cap_left)" -gt 480 ]; then
  TUNE_LIMIT=90 gpu_tune_vision
else
  echo "---- vision tuning skipped: $(cap_left) s left"
fi
gpu_rollout_and_close 420 220
