#!/usr/bin/env bash
# Session 22, the tables call (H100), ad8b1d1's binaries and defaults (the fold of s22a reverted; session 21's retired
# KV bases freed on the refresh worker, measured in s22a):
#   1. issue 6's sweep, one process with dense;
#   2. issue 7's five arms in rollout, 300 serves an arm, and the contention phase of the two refresh arms.
# Logs packed in $OUT/s22b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s22b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s22b
gpu_setup s22b
gpu_clock_start
gpu_sweep default "$BIN"
gpu_rollout_and_close 400 220
