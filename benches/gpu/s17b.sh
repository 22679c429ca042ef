#!/usr/bin/env bash
# Session 17, second call, on the machine s17a.sh left warm. .gpubin: bins.tar.xz = the binaries with
# FL_BASE_TILES (attention_flash.cu: whole base tiles take a lean loader and, when all 64 columns are valid, the
# unmasked softmax), old.tar.xz = the binaries s17a ran (194e343).
#   1. core CUDA tests on the new binaries (kernels: the flash kernels against the CPU op at the reuse shapes, the
#      key-group tests; parity; cuda_graphs);
#   2. issue 6's sweep, new then old binaries, then new again (one process each, 20 runs 20 ms apart): the A/B;
#   3. the in-graph ViT GEMM algorithm choice (oft_serve_gpu --tune-vision 3, new binaries): heuristic and
#      tuned picks in alternating rounds, if 150 s are left;
#   4. ncu's per-kernel times of one reuse primary r = 0.9 serve (profile.sh), if 90 s are left.
# Predicted (SASS of session 7: a base tile ≈ 2× a fresh tile's instructions; ncu of session 9: the loop is latency
# bound, time ∝ instructions): the 375 + 230 launch −20 to −30 % (5 of its 10 tiles are base), LLM −0.2 to −0.4 ms
# at reuse primary / vc+refresh; 145 + 460 (8 of 10 base) −30 to −40 %, LLM −0.3 to −0.5 at reuse all; delete
# and dense rows unchanged (no base tile; their last tile is partial and keeps the mask).
# At most 8 files come back: logs go into $OUT/s17b.tar.xz, the printout into $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s17b.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
BACK="${OUT:-/tmp/s17b_back}"
mkdir -p "$BACK"
export OUT=/tmp/s17b_work
exec > >(tee "$BACK/stdout.txt") 2>&1
trap 'tar cJf "$BACK/s17b.tar.xz" -C "$OUT" . 2>/dev/null; echo "packed $(du -h "$BACK/s17b.tar.xz" | cut -f1)"' EXIT
gpu_setup s17b
gpu_tests_core
gpu_clock_start
sweep() {  # LABEL BIN
  gpu_mark "sweep $1"
  timeout 110 "$2/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 > "$OUT/sweep_$1.log" 2>&1
  rcs="$rcs sweep_$1=$?"
  echo "---- dense + sweep, $1 binaries, at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete|vc|vp)" "$OUT/sweep_$1.log"
}
sweep new "$BIN"
[ -d "$BIN/old" ] && sweep old "$BIN/old"
[ "$(cap_left)" -gt 220 ] && sweep new2 "$BIN"
if [ "$(cap_left)" -gt 150 ]; then
  gpu_mark "tune vision"
  timeout $(( $(cap_left) - 5 )) "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 --tune-vision 3 > "$OUT/serve_tune.log" 2>&1
  rcs="$rcs serve_tune=$?"
  grep -E "^  (vision|llm|head|serve) |tuning in the graph|^    (SigLIP|DINOv2)|^  (arm|heuristic|tuned)|Error|error" "$OUT/serve_tune.log"
else
  echo "---- vision tuning skipped: $(cap_left) s left"
fi
gpu_clock_summary
# Per-kernel GPU time of one sparse serve (reuse primary r = 0.9, new binaries; ncu, one graph node at a time),
# never profiled before: where the 375 + 230 decoder's time goes besides its GEMMs.
if [ "$(cap_left)" -gt 90 ]; then
  echo "---- per-kernel profile of one reuse primary r = 0.9 serve ($(cap_left) s left)"
  OUT="$OUT/profile" PROFILE_TIMEOUT=$(( $(cap_left) - 15 )) PROFILE_ARGS='--sweep --arm "reuse primary r=0.9"' \
    bash "$here/profile.sh" 2>&1 | tail -36
fi
echo "rc:$rcs total $(el) s"
