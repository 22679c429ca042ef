#!/usr/bin/env bash
# Session 24, first call (H100):
#   1. every CUDA test (the skip-mode warm-up's CUDA body among them, unrun on a card until now);
#   2. `cleangate demo` on the card (the service and a simulated controller through iceoryx2, vc+refresh on
#      synthetic:oft-7b, 60 chunks at W = 400 ms): the start-up lines (loading, warm-up, the skip warm-up) and
#      the latency table;
#   3. issue 6's sweep with the defaults (the tuning lines show how many candidates are the heuristic's own);
#   4. the upload stage: three arms with the views staged through page-locked memory (default) and from
#      pageable memory (CLEANGATE_PINNED_UPLOAD=0), 20 ms apart, then 200 ms apart;
#   5. a short rollout (vc+refresh, vp+refresh, dense; 100 serves an arm) with this commit's binaries and with
#      23542c9's (old.tar.xz), alternated.
# Logs packed in $OUT/s24a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=590 bash benches/gpu/s24a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s24a
gpu_setup s24a
gpu_tests
grep -hE "skip_warm_up|warm_up" "$OUT"/refresh_engine_tests.log | head -4
gpu_clock_start
gpu_mark demo
timeout 150 "$BIN/cleangate" demo --model synthetic:oft-7b --device cuda --preset vc+refresh --chunks 60 \
  --episodes 1 --status-interval-s 0 --metrics-out "$OUT/demo.json" > "$OUT/demo.log" 2>&1
rcs="$rcs demo=$?"
echo "---- demo, vc+refresh on synthetic:oft-7b (rc ${rcs##*=}) at $(el) s"
grep -vE "loading synthetic|^\s*$" "$OUT/demo.log" | tail -32
SWEEP_TIMEOUT=120 gpu_sweep default "$BIN"
sed -n '/GEMM tuning/,/sum over shapes/p' "$OUT/sweep_default.log" | head -44
arms=(--arm dense --arm "delete primary r=0.9" --arm "vc+refresh r=0.9")
for gap in 20 200; do
  for pinned in 1 0; do
    label="pinned${pinned}_gap${gap}"
    gpu_mark "$label"
    CLEANGATE_PINNED_UPLOAD=$pinned timeout 90 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms "$gap" \
      "${arms[@]}" > "$OUT/sweep_$label.log" 2>&1
    rcs="$rcs $label=$?"
    echo "---- $label at $(el) s"; grep -E "^  (arm|dense|delete|vc)" "$OUT/sweep_$label.log"
  done
done
short() {  # LABEL BIN
  gpu_mark "rollout $1"
  timeout 150 "$2/rollout_gpu" --chunks 100 --window-ms 400 --episode 50 --arms vc+refresh,vp+refresh,dense \
    --contention-chunks 0 > "$OUT/rollout_$1.log" 2>&1
  rcs="$rcs rollout_$1=$?"
  echo "---- rollout $1 at $(el) s"; grep -E "^  (arm |vc|vp|dense)|A \(.*stage p50" "$OUT/rollout_$1.log"
}
[ "$(cap_left)" -gt 130 ] && short new "$BIN"
[ "$(cap_left)" -gt 130 ] && [ -d "$BIN/old" ] && short old "$BIN/old"
gpu_clock_summary
echo "rc:$rcs total $(el) s"
