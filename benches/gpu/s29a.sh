#!/usr/bin/env bash
# Session 29 (H100): the decoder's GEMM algorithms chosen in the serve's own graph (engine::decoder_tune,
# CLEANGATE_DECODER_TUNE=1; off by default). s28d found the graph stage of Blas::tune (8 launches over rotated W)
# no help: delete primary's LLM stage 8.375-8.470 ms with it, 8.427-8.430 without. 1. the core CUDA tests and
# skip_mechanisms (its new test runs the search on oft-tiny); 2. the target arms' sweep with the search (each arm
# tuned in its own graph after its warm-up serves) and without, alternated twice; the search lines printed.
#   run(command="CAP=420 bash benches/gpu/s29a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29a
gpu_setup s29a
gpu_tests_core
CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/skip_mechanisms_tests" --test-threads 1 > "$OUT/skip_mechanisms_tests.log" 2>&1
rcs="$rcs skip_mechanisms=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/skip_mechanisms_tests.log"
for round in 1 2; do
  [ "$(cap_left)" -gt 60 ] && CLEANGATE_DECODER_TUNE=1 SWEEP_TIMEOUT=75 gpu_sweep "tune$round" "$BIN" "${TARGET_ARMS[@]}"
  grep -E "decoder stage" "$OUT/sweep_tune$round.log"
  [ "$(cap_left)" -gt 40 ] && SWEEP_TIMEOUT=45 gpu_sweep "off$round" "$BIN" "${TARGET_ARMS[@]}"
done
echo "rc:$rcs total $(el) s"
