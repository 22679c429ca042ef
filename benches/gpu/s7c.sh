#!/usr/bin/env bash
# Session 7, third call (for an H100: issue 5's and 7's bars name it): the CUDA tests of 8148910's binaries
# (the lean tile loader in every exported flash kernel, the FFMA softmax, the 8-wide rmsnorm); the dense serve
# of those binaries and of aa14e6b's (.gpubin/old.tar.xz, the session's starting point) in one call;
# the PyTorch baseline; then the in-rollout benchmark's five arms (s6d.sh's harness) with the time left.
#   run(command="CAP=585 bash benches/gpu/s7c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s7c
gpu_tests_core
echo "tests done at $(el) s"
gpu_dense new "$BIN"
[ -d "$BIN/old" ] && gpu_dense old "$BIN/old"
gpu_torch
left=$(( ${CAP:-585} - 5 - $(el) ))
echo "---- rollout, five arms, ${left} s left"
ROLLOUT_TIMEOUT=$left gpu_rollout 300 "$left" --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}" | tail -24
echo "rc:$rcs total $(el) s"
