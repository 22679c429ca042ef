#!/usr/bin/env bash
# Session 6, the in-rollout benchmark: five arms, 300 serves each over two controllers whose windows start
# W/2 apart (each serve and refresh alone on the GPU), then 100 contention serves per refresh arm (B right
# after A). FLASH=<variant> forces a flash configuration (CLEANGATE_FLASH) for the whole run.
#   run(command="FLASH=v5 bash benches/gpu/s6d.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s6d
export CLEANGATE_FLASH="${FLASH:-}"
echo "CLEANGATE_FLASH=${CLEANGATE_FLASH:-default}"
gpu_rollout 300 "${ROLLOUT_TIMEOUT:-500}" --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}" | tail -24
echo "rc:$rcs total $(el) s"
