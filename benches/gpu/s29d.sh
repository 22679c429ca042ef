#!/usr/bin/env bash
# Session 29 (H100): every CUDA test suite on the session's final tree (the decoder's last_serve rows, the ablation
# checks in the decoder and ViT records, the decoder-tune test), and the dense + target-arm sweep once.
#   run(command="CAP=200 bash benches/gpu/s29d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29d
gpu_setup s29d
gpu_tests
[ "$(cap_left)" -gt 45 ] && SWEEP_TIMEOUT=45 gpu_sweep final "$BIN" "${TARGET_ARMS[@]}"
echo "rc:$rcs total $(el) s"
