#!/usr/bin/env bash
# Session 32 (H100): the key split's merge by columns (each part merges and stores half of O; part 0 no longer holds
# both O's: tma2s spilled at its 128 registers). (1) ptxas' report; (2) the kernels' flash_tma CUDA test (all six TMA
# kernels against the mma.sync kernel); (3) the short flash table, new then old (37c5038's bins: the merge before).
# The change is branch s32-split-merge (s32f ran 161f2d6; rebased as e8d98e1), not main; on main apply it first:
#   git apply benches/gpu/logs_s32/s32f/split_merge.patch && CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=150 bash benches/gpu/s32f.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
# s32f's flash table timed out (60 s) on a cold NVRTC cache: give it 120 s (CAP ≥ 250).
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s32f
gpu_setup s32f
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -6
case "$rcs" in *=[1-9]*) echo "rc:$rcs total $(el) s"; exit 1 ;; esac
CLEANGATE_FLASH_TABLE=short FLASH_TIMEOUT=60 gpu_flash_table "default|tma[12]s?"
mv "$OUT/flash_variants.log" "$OUT/flash_variants_new.log"
if [ "$(cap_left)" -gt 55 ]; then
  CLEANGATE_FLASH_TABLE=short timeout 55 "$BIN/old/cuda_check" --flash-variants > "$OUT/flash_variants_old.log" 2>&1
  echo "---- old flash table (rc $?)"
  grep -E "^flash (default|tma[12]s?) " "$OUT/flash_variants_old.log" | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-110
fi
echo "rc:$rcs total $(el) s"
