#!/usr/bin/env bash
# Session 5: s5c.sh's measurements without the rollout (tests, old vs new dense, sweep, GEMM tuning report,
# PyTorch, flash configurations), then Nsight Compute's stall and pipe sections for the dense LLM flash launch
# (605 × 605, 32 heads, d 128: the 5-warp kernel) — what the next flash kernel must change — and, with the
# time left under CAP, the per-kernel profile of one dense serve.
#   run(command="CAP=400 bash benches/gpu/s5b.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
export GPU_T0=$(date +%s)
CAP="${CAP:-400}" ROLLOUT=0 bash "$here/s5c.sh"
source "$here/common.sh"
gpu_setup s5b
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
timeout 60 "$NCU" -k regex:attention_flash_w5_bf16_d128 -s 2 -c 1 --section SpeedOfLight --section Occupancy \
  --section LaunchStats --section WarpStateStats --section SchedulerStats --section ComputeWorkloadAnalysis \
  --section MemoryWorkloadAnalysis "$BIN/cuda_check" --flash-variants > "$OUT/ncu_flash.log" 2>&1
echo "---- ncu, attention_flash_w5_bf16_d128 (rc $?)"
grep -vE "^==PROF==|^\s*$|^\s*-+\s*$|^\s*-{5,}" "$OUT/ncu_flash.log" | grep -vE "^\s+(OPT|INF|WRN)|^\s{10,}[a-z]" | sed -n '/attention_flash/,$p' | cut -c1-110 | head -70
gpu_profile "${CAP:-400}"
echo "rc:$rcs total $(el) s"
