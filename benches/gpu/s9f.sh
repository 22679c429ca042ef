#!/usr/bin/env bash
# Session 9, last call: why the wgmma flash kernel (g4b) is 1.5x slower than the mma.sync one (v8) at the
# 605-row LLM shape. Nsight Compute on one launch of each inside `cuda_check --flash-variants` (its first
# launch of that kernel), sections SpeedOfLight, ComputeWorkloadAnalysis (pipe utilisation), SchedulerStats,
# WarpStateStats (stall reasons), Occupancy, MemoryWorkloadAnalysis; then the SASS opcode histogram of both
# from the NVRTC cache. Lines printed are filtered to the numbers; the full ncu text comes back in $OUT.
#   run(command="bash benches/gpu/s9f.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s9f
export CLEANGATE_WGMMA=1
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
for k in g4b v8; do
  timeout 110 "$NCU" -k "regex:attention_flash_${k}_bf16_d128" -c 1 --section SpeedOfLight \
    --section ComputeWorkloadAnalysis --section SchedulerStats --section WarpStateStats --section Occupancy \
    --section MemoryWorkloadAnalysis "$BIN/cuda_check" --flash-variants > "$OUT/ncu_$k.txt" 2> "$OUT/ncu_$k.err"
  echo "---- ncu $k (rc $?) at $(el) s"
  grep -E "^ +[A-Z][A-Za-z0-9 /.()_-]+ +[a-zA-Z%/]* +[0-9.,]+$" "$OUT/ncu_$k.txt" | sed -E 's/ {2,}/  /g' | head -60
  grep -oE "(spends|stalled|bank conflict|Uncoalesced)[^.]*\." "$OUT/ncu_$k.txt" | head -6
  tail -3 "$OUT/ncu_$k.err"
done
bash "$here/sass_hist.sh" "$CLEANGATE_KERNEL_CACHE" /tmp/s9f_sass attention_flash_g4b_bf16_d128 attention_flash_v8_bf16_d128 2>&1 | head -12
echo "total $(el) s"
