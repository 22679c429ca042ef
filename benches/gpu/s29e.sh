#!/usr/bin/env bash
# Session 29 (H100): issue 7's in-rollout benchmark for the two refresh arms on the session's final binaries (last
# run in session 26): W = 400 ms, two controllers 200 ms apart, 300 serves an arm, episodes of 50 (first encode
# discarded), then the contention phase; refresh p50/p95/p99/max, late / overrun / miss counts.
#   run(command="CAP=300 bash benches/gpu/s29e.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29e
gpu_setup s29e
ARMS=vc+refresh,vp+refresh gpu_rollout_arms
echo "rc:$rcs total $(el) s"
