#!/usr/bin/env bash
# Ran in session 26 on an H100 (benches/RESULTS.md, session 26; logs in benches/gpu/logs_s26/s25c/).
# Written in session 25 and not run (no machine; see s25a.sh). The rest of s25a (H100), this commit's binaries (bins.tar.xz) against 50d5480's (old.tar.xz):
#   1. `cleangate demo` in event mode, old then new (event mode now polls while a GPU serve is in flight and around
#      each steady controller's next request, `engine::arrival`);
#   2. short rollouts (vc+refresh, vp+refresh, dense; 100 serves an arm), new then old, while time is left.
# Logs packed in $OUT/s25c.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=260 bash benches/gpu/s25c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s25c
gpu_setup s25c
gpu_clock_start
[ "$(cap_left)" -gt 60 ] && gpu_demo old "$BIN/old"
[ "$(cap_left)" -gt 60 ] && gpu_demo new "$BIN"
[ "$(cap_left)" -gt 85 ] && gpu_rollout_short new "$BIN" 100 vc+refresh,vp+refresh,dense
[ "$(cap_left)" -gt 80 ] && gpu_rollout_short old "$BIN/old" 100 vc+refresh,vp+refresh,dense
gpu_clock_summary
echo "rc:$rcs total $(el) s"
