#!/usr/bin/env bash
# Session 10: the in-rollout benchmark's five arms with the default kernels (mma.sync flash; s8d.sh set
# CLEANGATE_WGMMA=1, whose g4b kernel is ≈ 1 ms a dense serve slower), W = 400 ms, 300 serves per arm, the SM
# clock and its throttle reasons logged. The CUDA tests ran in s9g / s8d the same session.
#   run(command="CAP=480 bash benches/gpu/s10a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s10a
unset CLEANGATE_WGMMA
gpu_clock_start
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
