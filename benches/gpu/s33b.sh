#!/usr/bin/env bash
# Session 33 (H100): the ViTs' TMA attention in its three shapes (CLEANGATE_VISION_TMA=64: 64-row CTAs, s33a's kernel;
# 128: two warpgroups sharing the K/V tiles; s: the key split) against the mma.sync kernels (0), in the serve's graph.
# (1) ptxas' report; (2) the kernels' `tma` CUDA tests (every shape against the mma.sync kernel); (3) the target arms,
# one process each, 64 / 128 / s / 0 twice over; (4) the vision stage with its attention left out
# (CLEANGATE_VISION_ABLATE=flash: the floor a faster kernel approaches; outputs wrong, timing only).
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=330 bash benches/gpu/s33b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s33b
gpu_setup s33b
gpu_ptxas_tma
grep -A3 "Compiling entry function 'attention_flash_tmav" "$OUT/ptxas.txt" | grep -E "entry|Used|spill" | head -24
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -6
case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
sweep() {  # label [VAR=VALUE...]
  local label=$1
  shift
  env "$@" timeout 90 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 "${TARGET_ARMS[@]}" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs sweep_$label=$?"
  echo "== $label at $(el) s"; grep -E "^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$label.log" | cut -c1-110
}
for round in a b; do
  for v in 64 128 s 0; do
    [ "$(cap_left)" -gt 30 ] && sweep "v${v}_$round" CLEANGATE_VISION_TMA=$v
  done
done
[ "$(cap_left)" -gt 30 ] && sweep ablate_flash CLEANGATE_VISION_ABLATE=flash
echo "rc:$rcs total $(el) s"
