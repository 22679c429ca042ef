#!/usr/bin/env bash
# Session 24, fourth call (H100), this commit's binaries: issue 7's five arms in rollout (300 serves an arm) and the
# refresh arms' contention phase, with the upload stage in the stage lines.
# Logs packed in $OUT/s24d.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=450 bash benches/gpu/s24d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s24d
gpu_setup s24d
gpu_clock_start
gpu_rollout_and_close 360 220
