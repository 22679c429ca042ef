#!/usr/bin/env bash
# Session 18's call: session 17's s17d.sh (which never found a machine; dropped) with the in-graph ViT GEMM tuning moved before the
# rollout and bounded, because the tuning can change a default and the rollout, on an H200, repeats session 15's.
# .gpubin: bins.tar.xz = the binaries of this commit (f044436's FL_BASE_TILES kernels, and the a5 / a8 benchmark
# configurations, compiled only for the flash table), old.tar.xz = those of 194e343 (session 16's default), for the A/B. In order of need, cut by CAP:
#   1. core CUDA tests on the new binaries;
#   2. issue 6's sweep with the new binaries, then with the old (one process each, 20 runs 20 ms apart);
#   3. the flash kernels' SASS, one file each;
#   4. ncu's full set on the decoder's flash launches, stall samples per SASS instruction (≤ 90 s, if 70 left);
#   5. the flash table (cuda_check --flash-variants: a5 / a8, FL_AHEAD2, against v8 / w8 and the default's pick;
#      predicted: a8 0 to −8 % against w8 at 375 and 375 + 230 rows, a5 0 to −5 % against w5 at 605;
#      ≤ 100 s, if 200 left);
#   6. the in-graph ViT GEMM tuning (--tune-vision 3; ≤ 180 s, if 120 left);
#   7. issue 7's five arms in rollout, if 340 s are left.
# Predicted (against session 16's H200 sweep): LLM −0.1 to −0.3 ms at reuse primary and vc+refresh, −0.2 to −0.4
# at reuse of both views; delete and dense rows unchanged. Logs packed in $OUT/s18a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s18a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s18a
gpu_setup s18a
gpu_tests_core
gpu_clock_start
gpu_sweep new "$BIN"
[ -d "$BIN/old" ] && gpu_sweep old "$BIN/old"
gpu_flash_sass
if [ "$(cap_left)" -gt 70 ]; then
  limit=$(( $(cap_left) - 10 )); [ "$limit" -gt 90 ] && limit=90
  gpu_flash_ncu "$limit"
fi
if [ "$(cap_left)" -gt 200 ] && grep -q FL_AHEAD2 "$BIN/cuda_check"; then  # binaries that have a5 / a8
  # a5 / a8 (FL_AHEAD2: two tiles' copies in flight) against w5 / w8 (= v8 at 5 warps) and the default's pick.
  FLASH_TIMEOUT=100 gpu_flash_table 'v1|v8|a5|a8|default'
else
  echo "---- flash table skipped: $(cap_left) s left"
fi
if [ "$(cap_left)" -gt 120 ]; then
  TUNE_LIMIT=180 gpu_tune_vision
else
  echo "---- vision tuning skipped: $(cap_left) s left"
fi
gpu_rollout_and_close
