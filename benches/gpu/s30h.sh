#!/usr/bin/env bash
# Session 30 (H100): the pipelined TMA loop packing P after the P·V wait, as FA3 does (s30f: still C7513 with P packed
# during the P·V in flight). (1) ptxas' report; (2) the kernels' flash_tma CUDA test (all four TMA kernels against the
# mma.sync kernel); (3) the short flash table (CLEANGATE_FLASH_TABLE=short: v1, the default and the tma rows).
#   run(command="CAP=150 bash benches/gpu/s30h.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30h
gpu_setup s30h
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -6
CLEANGATE_FLASH_TABLE=short FLASH_TIMEOUT=60 gpu_flash_table "v1|default|tma1p?|tma2p?"
echo "rc:$rcs total $(el) s"
