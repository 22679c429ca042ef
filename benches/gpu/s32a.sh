#!/usr/bin/env bash
# Session 32 (H100): three changes on the serve's critical path, against the session-31 binaries in the same call.
#   - The TMA flash kernels store O through shared memory as 16-byte chunks (was 4-byte stores from the fragments).
#   - LayerNorm's 8-wide path with the row in registers (the action head's 8 × 28672 LayerNorm: ≈ 23 µs scalar).
#   - The patch GEMM's rows padded from 588 to 592 elements (16-byte rows: cuBLASLt's sm_90 kernels instead of an
#     sm_80 one, ≈ 16 µs a backbone).
# (1) ptxas' report on the TMA family; (2) the kernels' CUDA tests and the four service suites (new binaries);
# (3) the sweep's target arms, old / new / old / new, one process each (the vision search off, as in session 31's
# A/Bs); (4) the ViT GEMMs with their 1×1-cluster copies as candidates of the in-graph vision search
# (CLEANGATE_VISION_GEMM_WIDE=1) against the search over the heuristic's own, twice; (5) the short flash table, new
# then old.
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh   # new: bins.tar.xz; old.tar.xz = session 31's
#   run(command="CAP=570 bash benches/gpu/s32a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s32a
gpu_setup s32a
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
SUITE_TIMEOUT=100 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -14
echo "tests done at $(el) s"
for v in old new old2 new2; do
  [ "$(cap_left)" -gt 60 ] || break
  bin="$BIN"; [ "${v#old}" != "$v" ] && bin="$BIN/old"
  CLEANGATE_VISION_TUNE=0 SWEEP_TIMEOUT=75 gpu_sweep "$v" "$bin" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v"; grep -E "^  (vision|llm|head|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
# The ViT GEMMs' 1×1-cluster candidates (CLEANGATE_VISION_GEMM_WIDE=1) need the in-graph vision search (on by default).
for v in tuned wide tuned2 wide2; do
  [ "$(cap_left)" -gt 75 ] || break
  w=0; [ "${v#wide}" != "$v" ] && w=1
  CLEANGATE_VISION_GEMM_WIDE=$w SWEEP_TIMEOUT=90 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v (vision search on, CLEANGATE_VISION_GEMM_WIDE=$w)"
  grep -E "cleangate: vision stage|^  (vision|llm|head|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
if [ "$(cap_left)" -gt 70 ]; then
  CLEANGATE_FLASH_TABLE=short FLASH_TIMEOUT=60 gpu_flash_table "v1|default|tma[12]s?"
  mv "$OUT/flash_variants.log" "$OUT/flash_variants_new.log"
fi
if [ "$(cap_left)" -gt 70 ]; then
  CLEANGATE_FLASH_TABLE=short timeout 60 "$BIN/old/cuda_check" --flash-variants > "$OUT/flash_variants_old.log" 2>&1
  echo "---- old flash table (rc $?)"
  grep -E "^flash (v1|default|tma[12]s?) " "$OUT/flash_variants_old.log" | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-150
fi
echo "rc:$rcs total $(el) s"
