#!/usr/bin/env bash
# Session 30 (H100): the TMA flash kernels (attention_flash_tma.cu: fresh rows at d 128, TMA loads, wgmma, no
# barrier in the key loop). (1) ptxas' report on the family (nvcc, as NVRTC compiles it); (2) the kernels unit tests
# (CUDA bodies, with our GEMM built: hopper.cuh now feeds both sm_90a families), flash_tma's comparison with the
# mma.sync kernel among them; (3) the flash table's tma2 / tma1 rows against v1 and the launcher's default; (4) the
# sweep's LLM stage with CLEANGATE_FLASH_TMA=1 against the default, alternated, on the arms it touches (delete).
#   run(command="CAP=420 bash benches/gpu/s30b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s30b
gpu_setup s30b
gpu_ptxas_tma
CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 150 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
grep -hE "^test result|FAILED|panicked at|tma" "$OUT/kernels_tests.log" | head -12
[ "$(cap_left)" -gt 200 ] || { echo "rc:$rcs total $(el) s"; exit 0; }
FLASH_TIMEOUT=160 gpu_flash_table "v1|default|tma1|tma2"
ARMS=(--arm "delete primary r=0.9" --arm "delete all r=0.9")
for v in 0 1 0 1; do
  [ "$(cap_left)" -gt 50 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH_TMA=$v SWEEP_TIMEOUT=60 gpu_sweep "tma$v" "$BIN" "${ARMS[@]}" > /dev/null
  echo "tma=$v: $(grep -E "^  (llm|serve|reuse|delete) " "$OUT/sweep_tma$v.log" | awk '{printf "%s %s  ", $1, ($1=="llm"||$1=="serve" ? $3 : $(NF-2))}')"
done
echo "rc:$rcs total $(el) s"
