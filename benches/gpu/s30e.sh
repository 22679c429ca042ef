#!/usr/bin/env bash
# Session 30 (H100): issue 7's in-rollout benchmark, the five arms, on the binaries with the TMA flash kernels on by
# default (the decoder's unprobed attention: fresh rows and the reuse base at d 128): W = 400 ms, two controllers
# 200 ms apart, 300 serves an arm, episodes of 50 (first encode discarded), then the contention phase.
#   run(command="CAP=440 bash benches/gpu/s30e.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30e
gpu_setup s30e
gpu_clock_start
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
