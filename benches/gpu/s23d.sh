#!/usr/bin/env bash
# Session 23, a rerun of s23c's rollout (H100, same binaries) on another lease: in s23c every arm was slower than in
# s22b, dense included (15.61 against 15.11 ms), with the host-side gate time 0.090 against 0.050 ms and wider tails,
# which points at the machine rather than the code. Issue 7's five arms, 300 serves an arm, and the contention phase.
#   run(command="CAP=440 bash benches/gpu/s23d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s23d
gpu_setup s23d
nproc; uptime
gpu_clock_start
gpu_rollout_and_close 330 200
