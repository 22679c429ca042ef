#!/usr/bin/env bash
# Session 33 (H100): issue 7's rollout on the final code (five arms, 300 serves each over two sessions, episodes of 50,
# then contention), the SM clock logged; run right after s33c on the same machine.
#   run(command="CAP=430 bash benches/gpu/s33d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s33d
gpu_setup s33d
gpu_clock_start
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
