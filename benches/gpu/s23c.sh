#!/usr/bin/env bash
# Session 23, the tables call (H100), with the wide search of the accumulating GEMMs on by default (s23a / s23b):
#   1. every CUDA test (kernels unit tests, parity, cuda_graphs, skip_mechanisms, refresh_engine) with the defaults;
#   2. issue 6's sweep, one process with dense;
#   3. issue 7's five arms in rollout, 300 serves an arm, and the contention phase of the two refresh arms.
# Logs packed in $OUT/s23c.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=600 bash benches/gpu/s23c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s23c
gpu_setup s23c
gpu_tests
gpu_clock_start
SWEEP_TIMEOUT=150 gpu_sweep default "$BIN"
grep -E "decoder o/down" "$OUT/sweep_default.log"
gpu_rollout_and_close 360 220
