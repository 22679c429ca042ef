#!/usr/bin/env bash
# Session 19's second call (H100): is s19a's slower reuse of both views (LLM +0.50 ms at r = 0.7, +0.34 at 0.9 in
# the new binaries' process, not in the old's; same kernels and GEMM plans) the warm-up's vision search, or the
# process? Issue 6's sweep four times, one process each: old (194e343, session 16's default), new (this commit:
# the search on), new with CLEANGATE_VISION_TUNE=0, new again. Then, if 130 s are left, the flash table
# (cuda_check --flash-variants), whose default row now names the key-group kernel the launcher takes and holds it
# to the tolerance. Logs packed in $OUT/s19b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=330 bash benches/gpu/s19b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s19b
gpu_setup s19b
gpu_clock_start
[ -d "$BIN/old" ] && gpu_sweep old "$BIN/old"
gpu_sweep new "$BIN"
export CLEANGATE_VISION_TUNE=0
gpu_sweep notune "$BIN"
unset CLEANGATE_VISION_TUNE
gpu_sweep new2 "$BIN"
if [ "$(cap_left)" -gt 130 ]; then
  FLASH_TIMEOUT=$(( $(cap_left) - 15 )) gpu_flash_table 'default|groups'
else
  echo "---- flash table skipped: $(cap_left) s left"
fi
gpu_clock_summary
echo "rc:$rcs total $(el) s"
