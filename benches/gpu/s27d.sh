#!/usr/bin/env bash
# Session 27 (ran on an H200): s27c.sh again, as s27d, after two fixes to our accumulating GEMM
# (kernels/cuda/gemm_hopper.cu): one empty-barrier arrival a consumer warp instead of a thread (s27c ran its main loop
# at half the tensor cores' rate), and the split-K sum's remote loads issued before its adds. Same steps as s27c.sh.
#   run(command="CAP=380 bash benches/gpu/s27d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
S27_NAME=s27d exec bash "$(dirname "$0")/s27c.sh"
