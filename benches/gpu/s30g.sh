#!/usr/bin/env bash
# Session 30 (H100): issue 6's full sweep on the final tree (the TMA flash kernels on by default): dense, then reuse
# and delete at r = 0.5 / 0.7 / 0.9 / 0.97, primary-only and both views, and the presets, one process.
#   run(command="CAP=200 bash benches/gpu/s30g.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30g
gpu_setup s30g
SWEEP_TIMEOUT=160 gpu_sweep default "$BIN"
echo "rc:$rcs total $(el) s"
