#!/usr/bin/env bash
# Session 30 (H100): the TMA flash kernels with the KV base (whole base tiles, the unnamed rows masked by a bitmap).
# (1) ptxas' report; (2) the kernels unit tests (CUDA), flash_tma's base cases among them; (3) the flash table's tma
# rows at every d 128 shape; (4) the service's CUDA suites with CLEANGATE_FLASH_TMA=1 (the decoder graphs on the new
# kernels); (5) the sweep's target arms with CLEANGATE_FLASH_TMA=1 against the default, alternated.
#   run(command="CAP=560 bash benches/gpu/s30c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30c
gpu_setup s30c
gpu_ptxas_tma
CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 150 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -8
FLASH_TIMEOUT=160 gpu_flash_table "default|tma1p?|tma2p?"
CLEANGATE_FLASH_TMA=1 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -12
echo "---- at $(el) s"
for v in 1 p 0; do
  [ "$(cap_left)" -gt 80 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=$v SWEEP_TIMEOUT=75 gpu_sweep "tma$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "tma=$v: $(grep -E "^  (llm|serve|arm|dense|reuse|delete|vc|vp)" "$OUT/sweep_tma$v.log" | awk '{printf "%s %s | ", $1 " " $2, $0 ~ /^  (llm|serve)/ ? $3 : ""}' | cut -c1-400)"
done
echo "rc:$rcs total $(el) s"
