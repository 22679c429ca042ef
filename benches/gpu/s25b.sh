#!/usr/bin/env bash
# Ran in session 26 on an H100 (benches/RESULTS.md, session 26; logs in benches/gpu/logs_s26/s25b/).
# Written in session 25 and not run (no machine; see s25a.sh). This commit's binaries with the defaults s25a settles (a CLEANGATE_* variable
# given to the call is passed on): issue 6's whole sweep, `cleangate demo` in event mode (old.tar.xz's binaries, then
# these), then issue 7's five arms in rollout (300 serves an arm)
# and the refresh arms' contention phase.
# Logs packed in $OUT/s25b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s25b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s25b
gpu_setup s25b
gpu_clock_start
env | grep -E "^CLEANGATE_(ACC|GEMM|PDL|FLASH)" || true
SWEEP_TIMEOUT=130 gpu_sweep default "$BIN"
# `cleangate demo` in event mode, old binaries then new (event mode's polling windows).
gpu_demo old "$BIN/old"
gpu_demo new "$BIN"
gpu_rollout_and_close 380 220
