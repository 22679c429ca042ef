#!/usr/bin/env bash
# After s8c.sh has shown the wgmma flash kernels within tolerance: the rest of the CUDA tests (skip_mechanisms,
# refresh_engine) with them (CLEANGATE_WGMMA=1 unless the caller sets it); the in-rollout benchmark's five
# arms (W = 400 ms, 300 serves per arm); the PyTorch baseline back to back and with serves 200 ms apart, and
# the dense serve 200 ms apart (session 7 measured the rollout's dense arm 0.5 ms under oft_serve_gpu's
# back-to-back number), the SM clock logged per phase.
#   run(command="CAP=570 bash benches/gpu/s8d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s8d
export CLEANGATE_WGMMA=${CLEANGATE_WGMMA:-1}
gpu_clock_start
gpu_tests_sparse
for gap in 0 200; do
  gpu_dense_gap $gap
  gpu_torch_gap $gap
done
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
