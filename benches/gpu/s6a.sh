#!/usr/bin/env bash
# Session 6, first call: Nsight Compute's full section set (stall reasons, pipes, memory, per-instruction
# SASS samples) for the dense LLM flash launch (605 × 605, 32 heads, d 128) in two configurations: v4 (5 warps,
# 2 blocks/SM: what the launcher runs) and v2 (4 warps, 3 blocks/SM). Uses the carried binaries only.
#   run(command="bash benches/gpu/s6a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s6a
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
for v in v4 v2; do
  timeout 120 "$NCU" --set full --import-source no -k regex:attention_flash_${v}_bf16_d128 -s 2 -c 1 \
    -o "$OUT/flash_$v" "$BIN/cuda_check" --flash-variants > "$OUT/ncu_$v.run.log" 2>&1
  echo "---- ncu $v (rc $?)"
  "$NCU" --import "$OUT/flash_$v.ncu-rep" --page details --print-details all > "$OUT/ncu_${v}_details.log" 2>&1
  "$NCU" --import "$OUT/flash_$v.ncu-rep" --page source --csv --print-source sass > "$OUT/ncu_${v}_sass.csv" 2>&1
  xz -T4 "$OUT/ncu_${v}_sass.csv"
  grep -E "Duration|Registers Per|Achieved Occupancy|Warp Cycles Per Issued|Issue Slots Busy|Stall|L2 Hit|Compute \(SM\) Throughput|Memory Throughput|Theoretical Occupancy|Block Limit" "$OUT/ncu_${v}_details.log" | head -60
done
echo "total $(el) s"
