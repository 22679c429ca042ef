#!/usr/bin/env bash
# Session 30 (H100): the TMA flash kernels on by default; the pipelined key loop with P's registers pinned past the
# P·V wait (s30c: ptxas serialised every wgmma of tma2p / tma1p, C7513). (1) ptxas' report; (2) the kernels unit
# tests (CUDA); (3) the flash table's tma rows; (4) ncu on tma2 and tma2p at 375 × 375 (flash_tma's first case);
# (5) the sweep's target arms: the new default, CLEANGATE_FLASH_TMA=p, and =0 (the mma.sync kernels).
#   run(command="CAP=400 bash benches/gpu/s30d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30d
gpu_setup s30d
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 150 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -8
FLASH_TIMEOUT=160 gpu_flash_table "default|tma1p?|tma2p?"
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
CLEANGATE_CUDA_TESTS=1 timeout 100 "$NCU" -k "regex:attention_flash_tma2p?_d128" -c 2 --set full --clock-control none \
  -o "$OUT/ncu_tma" -f "$BIN/kernels_tests" --test-threads 1 tma_flash_matches > "$OUT/ncu_run.txt" 2>&1
echo "---- ncu rc $? at $(el) s"
"$NCU" --import "$OUT/ncu_tma.ncu-rep" --page details > "$OUT/ncu_details.txt" 2>&1
grep -E "^  [a-z_]+|Duration|Issue Slots Busy|Eligible Warps|Warp Cycles Per Issued|Registers Per|Achieved Occupancy|Executed Instructions  |L2 Hit|Mem Busy|Max Bandwidth|L1/TEX Cache Throughput|L2 Cache Throughput" \
  "$OUT/ncu_details.txt" | sed -E 's/ {2,}/  /g' | head -40
"$NCU" --import "$OUT/ncu_tma.ncu-rep" --page source --print-source sass --csv > "$OUT/ncu_source.csv" 2> "$OUT/ncu_source.err"
python3 benches/gpu/ncu_stalls.py "$OUT/ncu_source.csv" 8 2>&1 | grep -E "^==|by opcode|by reason" | cut -c1-260
for v in 1 p 0; do
  [ "$(cap_left)" -gt 70 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=$v SWEEP_TIMEOUT=75 gpu_sweep "tma$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== tma=$v"; grep -E "^  (llm|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_tma$v.log" | cut -c1-110
done
echo "rc:$rcs total $(el) s"
