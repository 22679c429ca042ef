#!/usr/bin/env bash
# Session 12, the call to make if only one machine comes: the CUDA tests of sessions 11–12's code (kernels unit
# tests incl. the 5 / 8-warp split kernels, parity, cuda_graphs, skip_mechanisms incl. the host crop against the
# graph's and the pruner's gathered rows, refresh_engine), then issue 7's five-arm in-rollout benchmark with the
# default kernels (W = 400 ms, 300 serves per arm, the SM clock and its throttle reasons logged).
# Predicted against session 10's s8d (which ran the g4b wgmma flash kernel, ≈ 1 ms slower): vc+refresh serve p50
# ≈ 13.2–13.5 ms (the default kernels, and VLA-Cache's pixel views cropped on the host while the vision graph
# runs instead of copied back after it), vp+refresh ≈ 13.0–13.5 (the pruner's candidate gather and its distance
# matrix over the rayon pool); refresh p99 ≤ 18 ms, 0 misses.
#   run(command="CAP=540 bash benches/gpu/s12a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s12a
unset CLEANGATE_WGMMA
gpu_tests_core
gpu_tests_sparse
echo "tests done at $(el) s:$rcs"
gpu_clock_start
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
