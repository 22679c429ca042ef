#!/usr/bin/env bash
# Session 17's call for the next machine that comes (none came in session 17). .gpubin: bins.tar.xz = the binaries
# of f044436 (FL_BASE_TILES: whole KV-base key tiles take a lean loader and, all 64 columns valid, the unmasked
# softmax), old.tar.xz = those of 194e343 (session 16's default), for the A/B. In order of need, cut by CAP:
#   1. core CUDA tests on the new binaries (kernels, incl. the flash kernels against the CPU op at the reuse
#      shapes and the key-group tests; parity; cuda_graphs);
#   2. issue 6's sweep with the new binaries, then with the old (one process each, 20 runs 20 ms apart);
#   3. the flash kernels' SASS, one file each (gpu_flash_sass);
#   4. ncu's full set on the decoder's flash launches, with the stall samples per SASS instruction (gpu_flash_ncu),
#      if 70 s are left (at most 90 s);
#   5. issue 7's five arms in rollout with the new binaries (300 serves an arm), if 340 s are left;
#   6. the in-graph ViT GEMM tuning (--tune-vision 3), if 150 s are left.
# Predicted (H200, against session 16's sweep; the SASS and the reasoning: benches/RESULTS.md, session 17): LLM
# −0.1 to −0.3 ms at reuse primary and vc+refresh, −0.2 to −0.4 at reuse of both views; delete and dense rows
# unchanged. The logs come back packed in $OUT/s17d.tar.xz, the printout in $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s17d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s17d
gpu_setup s17d
gpu_tests_core
gpu_clock_start
gpu_sweep new "$BIN"
[ -d "$BIN/old" ] && gpu_sweep old "$BIN/old"
gpu_flash_sass
if [ "$(cap_left)" -gt 70 ]; then
  limit=$(( $(cap_left) - 10 )); [ "$limit" -gt 90 ] && limit=90
  gpu_flash_ncu "$limit"
fi
if [ "$(cap_left)" -gt 340 ]; then
  CHUNKS=150 gpu_rollout_arms
else
  echo "---- rollout skipped: $(cap_left) s left"
fi
gpu_clock_summary
[ "$(cap_left)" -gt 150 ] && gpu_tune_vision
echo "rc:$rcs total $(el) s"
