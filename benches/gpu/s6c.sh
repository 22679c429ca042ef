#!/usr/bin/env bash
# Session 6, measurements: the CUDA tests; the previous binaries' dense serve (.gpubin/old.tar.xz); the flash
# configuration table at the OFT shapes (the two-m-tile v5/v6/v7 beside v2/v3/v4); the new dense serve with
# the launcher's choice; the PyTorch baseline; the old binaries' dense serve; the dense serve + sparse sweep
# with the launcher's choice; the dense serve with the table's fastest 605-row configuration forced
# (CLEANGATE_FLASH) when it beats the launcher's kernel by more than 1 %; with time left under CAP, Nsight
# Compute's full sections of the 5-warp kernel's and that configuration's LLM launch.
#   run(command="CAP=480 bash benches/gpu/s6c.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s6c
gpu_tests
echo "tests done at $(el) s"
timeout 120 "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
rcs="$rcs variants=$?"
echo "---- flash configurations at $(el) s (v2/v3/v4: 4/8/5 warps; v5/v6/v7: 5/4/3 warps × 2 m-tiles; v8: v4 with the lean tile loader)"
grep -E "^flash |differ|error" "$OUT/flash_variants.log" | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-160
best=$(grep -E "^flash v[0-9] +llm 605 " "$OUT/flash_variants.log" | awk '{print $6, $2}' | sort -n | head -1)
dflt=$(grep -E "^flash default +llm 605 " "$OUT/flash_variants.log" | awk '{print $6}')
echo "fastest at 605 rows: ${best:-none} (launcher's kernel: ${dflt:-?} ms)"
# Force the fastest configuration for a second dense run only when it beats the launcher's kernel by > 1 %
# (a forced configuration applies to every flash launch, the ViTs' and the sparse shapes' too).
force=$(echo "${best:-} ${dflt:-}" | awk 'NF == 3 && $1 < 0.99 * $3 {print $2}')
best=$(echo "${best:-}" | awk '{print $2}')
timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_new.log" 2>&1
echo "---- new binaries, dense, launcher's choice (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) |GEMM tuning|^    +[0-9]+ ×" "$OUT/serve_new.log"
gpu_torch
gpu_dense_old
t=$(( ${CAP:-480} - 10 - $(el) )); [ "$t" -lt 30 ] && t=30
timeout "$t" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/serve_sweep.log" 2>&1
echo "---- new binaries, launcher's choice, dense + sweep (rc $?) at $(el) s"
grep -vE "loading .*%|^oft|L = |host prep|total |GEMM tuning|^    +[0-9]+ ×" "$OUT/serve_sweep.log" | tail -26
if [ -n "${force:-}" ] && [ "$(( ${CAP:-480} - 60 - $(el) ))" -gt 0 ]; then
  CLEANGATE_FLASH=$force timeout 90 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_forced.log" 2>&1
  echo "---- new binaries, CLEANGATE_FLASH=$force, dense (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_forced.log"
fi
echo "measurements done at $(el) s"
left=$(( ${CAP:-480} - 15 - $(el) ))
if [ -n "${best:-}" ] && [ "$left" -gt 60 ]; then
  NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
  for v in v4 "$best"; do
    [ "$(( ${CAP:-480} - 15 - $(el) ))" -gt 40 ] || break
    timeout 60 "$NCU" --set full --import-source no -k regex:attention_flash_${v}_bf16_d128 -s 2 -c 1 \
      -o "$OUT/flash_$v" "$BIN/cuda_check" --flash-variants > "$OUT/ncu_$v.run.log" 2>&1
    echo "---- ncu $v (rc $?) at $(el) s"
    "$NCU" --import "$OUT/flash_$v.ncu-rep" --page details --print-details all > "$OUT/ncu_${v}_details.log" 2>&1
    grep -E "^ +(Duration|Registers Per Thread|Achieved Occupancy|Warp Cycles Per Issued Instruction|Issue Slots Busy|L2 Hit Rate|Compute \(SM\) Throughput|Memory Throughput|Executed Ipc Active|DRAM Throughput)" "$OUT/ncu_${v}_details.log" | head -12
    rm -f "$OUT/flash_$v.ncu-rep"
  done
fi
echo "rc:$rcs total $(el) s"
