#!/usr/bin/env bash
# Session 20's first call (H100): the checks session 19 left unrun, without s19d's ncu halves (the sweep alone
# says whether the reuse-all gap goes with the KV-base copy, which af5e912 removed from the sweep's serves).
#   1. the core CUDA tests (cuda_graphs has staged_kv_base_is_the_base_the_serve_names, never run on a GPU);
#   2. issue 6's sweep, this commit's binaries and 194e343's (old) in the same call: prediction, reuse rows
#      −0.09 (primary) / −0.18 ms (both views) against session 19's, delete rows and dense unchanged;
#   3. the sweep with CLEANGATE_PDL=1 (never run on an H100; −0.06 ms on the H200);
#   4. vc+refresh in rollout (a new base every serve) with CLEANGATE_PRESTAGE=0 and 1, twice each, alternated:
#      predicted −0.05 to −0.15 ms serve p50 with the switch.
# Logs packed in $OUT/s20a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=460 bash benches/gpu/s20a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s20a
gpu_setup s20a
gpu_tests_core
gpu_clock_start
gpu_sweep new "$BIN"
gpu_sweep old "$BIN/old"
if [ "$(cap_left)" -gt 250 ]; then
  CLEANGATE_PDL=1 gpu_sweep pdl "$BIN"
fi
for round in 1 2; do
  for v in 0 1; do
    [ "$(cap_left)" -gt 60 ] || break 2
    gpu_rollout_short "prestage${v}_$round" "$BIN" 150 vc+refresh CLEANGATE_PRESTAGE=$v
  done
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
