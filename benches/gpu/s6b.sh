#!/usr/bin/env bash
# Session 6: the two-m-tile flash configurations (v5 = 5 warps × 2, v6 = 4 × 2, v7 = 3 × 2) on the GPU: the
# kernels' unit tests, the configuration table (bitwise equality with v1, median times, registers, spills,
# blocks per SM) at the OFT shapes, Nsight Compute's full sections for the dense LLM launch under v4 (what
# the launcher runs) and v5, and the dense serve with each configuration forced (CLEANGATE_FLASH), all in
# one process chain on one card.
#   run(command="bash benches/gpu/s6b.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s6b
CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"; grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head
timeout 120 "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
rcs="$rcs variants=$?"
echo "---- flash configurations at $(el) s"
grep -E "^flash |differ|error" "$OUT/flash_variants.log" | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-150
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
for v in v4 v5; do
  timeout 120 "$NCU" --set full --import-source no -k regex:attention_flash_${v}_bf16_d128 -s 2 -c 1 \
    -o "$OUT/flash_$v" "$BIN/cuda_check" --flash-variants > "$OUT/ncu_$v.run.log" 2>&1
  echo "---- ncu $v (rc $?) at $(el) s"
  "$NCU" --import "$OUT/flash_$v.ncu-rep" --page details --print-details all > "$OUT/ncu_${v}_details.log" 2>&1
  "$NCU" --import "$OUT/flash_$v.ncu-rep" --page source --csv --print-source sass > "$OUT/ncu_${v}_sass.csv" 2>&1
  xz -T4 "$OUT/ncu_${v}_sass.csv"
  grep -E "^ +(Duration|Registers Per Thread|Achieved Occupancy|Warp Cycles Per Issued Instruction|Issue Slots Busy|L2 Hit Rate|Compute \(SM\) Throughput|Memory Throughput|Theoretical Occupancy|Executed Ipc Active|L1/TEX Hit Rate|DRAM Throughput)" "$OUT/ncu_${v}_details.log" | head -20
  grep -E "Stall|stall" "$OUT/ncu_${v}_details.log" | cut -c1-160 | head -12
done
for v in default v5 v6 v7 v4; do
  f=""; [ "$v" != default ] && f=$v
  CLEANGATE_FLASH=$f timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_$v.log" 2>&1
  echo "---- dense serve, flash $v (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_$v.log"
done
echo "rc:$rcs total $(el) s"
