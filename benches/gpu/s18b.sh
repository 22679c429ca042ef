#!/usr/bin/env bash
# Session 18's H100 call, for issues 6 and 7's tables when s18a ran on an H200 (or to repeat them): core CUDA
# tests, issue 6's sweep with the new binaries (dense, reuse / delete at r ∈ {0.5, 0.7, 0.9, 0.97}, primary and
# both views), then issue 7's five arms in rollout (W = 400 ms, 300 serves an arm over two controllers), if 340 s
# are left. Logs packed in $OUT/s18b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=450 bash benches/gpu/s18b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s18b
gpu_setup s18b
gpu_tests_core
gpu_clock_start
gpu_sweep new "$BIN"
gpu_rollout_and_close
