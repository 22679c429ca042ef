#!/usr/bin/env bash
# Session 28 (H100): the core CUDA tests on fabb38d's binaries (blas.rs / cuda_backend.rs review mends have not run on
# a card), then s27f's Nsight Compute profile of cuBLASLt's pick and ours at the 375-row o-projection.
#   run(command="bash benches/gpu/s28a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s28a
gpu_tests_core
echo "rcs:$rcs"
OUT_BACK="$OUT" bash "$here/s27f.sh"
