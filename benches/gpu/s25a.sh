#!/usr/bin/env bash
# Session 25, first call (H100). This commit's binaries (bins.tar.xz) against 50d5480's (old.tar.xz):
#   1. every CUDA test (the last layer past its attention computes only the output rows: the head rows of a
#      serve, none for a refresh; the accumulating GEMMs' timing adds cluster-shape copies of the heuristic's
#      candidates instead of session 23's wide set);
#   2. issue 6's target rows (dense, vc+refresh, vp+refresh, delete / reuse × primary / all at r = 0.9), old / new /
#      new with CLEANGATE_ACC_GEMM_WIDE=0 (the heuristic's own candidates only), two alternated rounds;
#   3. short rollouts (vc+refresh, vp+refresh, dense; 100 serves an arm), old and new, while time is left.
# Logs packed in $OUT/s25a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=590 bash benches/gpu/s25a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s25a
gpu_setup s25a
gpu_tests
gpu_clock_start
arms=(--arm dense --arm "vc+refresh r=0.9" --arm "vp+refresh r=0.9" --arm "delete primary r=0.9"
  --arm "reuse primary r=0.9" --arm "delete all r=0.9" --arm "reuse all r=0.9")
for r in 1 2; do
  [ "$(cap_left)" -gt 200 ] || break
  SWEEP_TIMEOUT=100 gpu_sweep "old$r" "$BIN/old" "${arms[@]}"
  SWEEP_TIMEOUT=100 gpu_sweep "new$r" "$BIN" "${arms[@]}"
  CLEANGATE_ACC_GEMM_WIDE=0 SWEEP_TIMEOUT=100 gpu_sweep "narrow$r" "$BIN" "${arms[@]}"
done
echo "---- accumulating GEMM tuning, new1 (candidates (the heuristic's own), heuristic ms, best ms (rank; id tile split cluster))"
grep -E "Accumulate" "$OUT/sweep_new1.log" | head -40
short() {  # LABEL BIN
  gpu_mark "rollout $1"
  timeout 110 "$2/rollout_gpu" --chunks 100 --window-ms 400 --episode 50 --arms vc+refresh,vp+refresh,dense \
    --contention-chunks 0 > "$OUT/rollout_$1.log" 2>&1
  rcs="$rcs rollout_$1=$?"
  echo "---- rollout $1 at $(el) s"; grep -E "^  (vc|vp|dense)|A \(.*stage p50|refresh" "$OUT/rollout_$1.log" | head -12
}
[ "$(cap_left)" -gt 100 ] && short new "$BIN"
[ "$(cap_left)" -gt 100 ] && short old "$BIN/old"
gpu_clock_summary
echo "rc:$rcs total $(el) s"
