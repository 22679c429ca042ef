#!/usr/bin/env bash
# Session 36, the second call (on s36a's warm H100): does the serves' spacing alone lift the refresh arms' LLM stage
# in rollout above the sweep's? (s34a / s35c: 0.12–0.36 ms above with a serve every 200 ms, the decoder's wait for
# the host 0.01–0.06.) The two refresh arms in rollout (100 serves an arm, no contention phase), new binaries, one
# process each, alternating W = 400 ms (two controllers 200 ms apart: the GPU idles ≈ 170 ms between a refresh and
# the next serve) and W = 60 (30 ms apart: ≈ 3 ms idle, about the sweep's spacing), then old (6558575) /
# new at W = 400, two rounds with the time left, vc too (the one-copy inputs' A/B in rollout: vc's decoder wait is the largest). Predicted, if spacing is the cause: W = 60
# LLM ≈ the sweep's (s36a), W = 400 0.1–0.4 ms above; if not, the two equal.
# TESTS=1 first runs the CUDA tests of the one-copy inputs (skip_mechanisms, refresh_engine, cuda_graphs; no timing if
# one fails), for a call on a fresh machine; SWEEP=1 then the target arms' sweep (the sweep's LLM stage to set the
# rollout's against) with both views' r = 0.97 rows (ee4b749: reuse unsplit on the TMA kernels, predicted LLM −0.35
# to −0.5 ms, below r = 0.9's), then vc+refresh and reuse primary with `--restage` (their KV base staged every serve,
# as in rollout; session 20 measured the copy at vision +0.06 ms): predicted vision +0.04–0.06 ms, as rollout against
# sweep in s34b / s35c, and LLM unchanged.
#   run(command="CAP=560 bash benches/gpu/s36b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
#   run(command="TESTS=1 SWEEP=1 CAP=420 bash benches/gpu/s36b.sh", carry=[".gpubin"], kind="nvidia-h200")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s36b
gpu_setup s36b
[ "${TESTS:-0}" = 1 ] && gpu_tests_decoder && gpu_tests_gpu_resize
gpu_clock_start
if [ "${SWEEP:-0}" = 1 ]; then
  SWEEP_TIMEOUT=36 gpu_sweep ref "$BIN" "${TARGET_ARMS[@]}" --arm "reuse all r=0.97" --arm "delete all r=0.97" > /dev/null
  grep -E "^  (arm|dense|vc|vp|reuse|delete)" "$OUT/sweep_ref.log" | cut -c1-130
  # The same two reuse arms with their base restaged every serve, as a refresh's swap-in makes a rollout do.
  SWEEP_TIMEOUT=25 gpu_sweep restage "$BIN" --restage --arm "vc+refresh r=0.9" --arm "reuse primary r=0.9" > /dev/null
  grep -E "^  (arm|vc|reuse)" "$OUT/sweep_restage.log" | cut -c1-130
fi
spaced() {  # spaced LABEL BIN W [ARMS]: ≈ 57 s for the two refresh arms at W = 400 (s34a), ≈ 25 s more with vc
  local limit=80
  [ -n "${4:-}" ] && limit=110
  [ "$(cap_left)" -gt "$limit" ] || return 0
  gpu_mark "rollout_$1"
  timeout "$limit" "$2/rollout_gpu" --chunks 100 --contention-chunks 0 --window-ms "$3" --episode 50 \
    --arms "${4:-vc+refresh,vp+refresh}" > "$OUT/rollout_$1.log" 2>&1
  rcs="$rcs rollout_$1=$?"
  echo "== rollout $1 (W = $3 ms) at $(el) s"
  grep -E "^  (vc|vp)|stage p50|decoder wait" "$OUT/rollout_$1.log" | cut -c1-170
}
for round in 1 2; do  # each round: the spacing pair, then the old / new pair
  spaced "w400_$round" "$BIN" 400
  spaced "w60_$round" "$BIN" 60
  spaced "old_$round" "$BIN/old" 400 vc+refresh,vp+refresh,vc
  spaced "new_$round" "$BIN" 400 vc+refresh,vp+refresh,vc
done
# Session 37: 256 × 256 frames (LIBERO's), the views resized on the host against CLEANGATE_GPU_RESIZE=1 (vc+refresh,
# W = 400, 60 serves, with the time left). Predicted: the upload stage ≈ 0.3–1 ms lower with the GPU resize, the
# vision and LLM stages unchanged.
for gr in 0 1; do
  [ "$(cap_left)" -gt 60 ] || break
  CLEANGATE_GPU_RESIZE=$gr timeout 60 "$BIN/rollout_gpu" --chunks 60 --contention-chunks 0 --window-ms 400 --episode 30 \
    --arms vc+refresh --frame-size 256 > "$OUT/rollout_f256_gr$gr.log" 2>&1
  rcs="$rcs f256_gr$gr=$?"
  echo "== 256 frames, CLEANGATE_GPU_RESIZE=$gr at $(el) s"
  grep -E "^  vc|stage p50" "$OUT/rollout_f256_gr$gr.log" | cut -c1-170
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
