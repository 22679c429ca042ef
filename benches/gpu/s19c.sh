#!/usr/bin/env bash
# Session 19's third call (H100): s19b found reuse of both views slower in every process that ran the service's
# warm-up (LLM r = 0.7: 8.12 ms against 7.67 without it; r = 0.9: 7.38 against 7.00), with or without the vision
# GEMM search, and nothing else changed. Is it the warm-up itself, and do the GEMM plans differ? Issue 6's sweep
# four times, one process each, alternating --no-service-warm-up and the default, each printing the serve
# stream's cached GEMM plans (shape, pointer alignments, algorithm) for a diff here. Logs packed in
# $OUT/s19c.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=250 bash benches/gpu/s19c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s19c
gpu_setup s19c
gpu_clock_start
gpu_sweep nowarm "$BIN" --no-service-warm-up --plans
gpu_sweep warm "$BIN" --plans
gpu_sweep nowarm2 "$BIN" --no-service-warm-up --plans
gpu_sweep warm2 "$BIN" --plans
gpu_clock_summary
echo "rc:$rcs total $(el) s"
