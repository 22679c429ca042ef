#!/usr/bin/env bash
# The in-rollout benchmark alone (one call: the five arms of issue 7 at 300 serves each took ≈ 75 s per arm
# on the H200 in session 4, too long to share a call with the tests and the serve table of s4a.sh).
#   run(command="bash benches/gpu/s4c.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s4c
t0=$(date +%s)
gpu_rollout 300 560 --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}"
echo "rc:$rcs total $(( $(date +%s) - t0 )) s"
