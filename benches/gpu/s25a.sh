#!/usr/bin/env bash
# Session 25, first call (H100). This commit's binaries (bins.tar.xz) against 50d5480's (old.tar.xz):
#   1. every CUDA test (the last layer past its attention computes only the output rows: the head rows of a
#      serve, none for a refresh; the accumulating GEMMs' timing adds cluster-shape copies of the heuristic's
#      candidates instead of session 23's wide set);
#   2. issue 6's target rows (dense, vc+refresh, vp+refresh, delete / reuse × primary / all at r = 0.9): old, then
#      new (the whole sweep), then new with CLEANGATE_ACC_GEMM_WIDE=0 (the heuristic's own candidates only);
#   3. `cleangate demo` in event mode, old then new (the IPC thread now polls while a serve is in flight);
#   4. short rollouts (vc+refresh, vp+refresh, dense; 100 serves an arm), new then old, while time is left.
# Logs packed in $OUT/s25a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=540 bash benches/gpu/s25a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s25a
gpu_setup s25a
gpu_tests
gpu_clock_start
arms=(--arm dense --arm "vc+refresh r=0.9" --arm "vp+refresh r=0.9" --arm "delete primary r=0.9"
  --arm "reuse primary r=0.9" --arm "delete all r=0.9" --arm "reuse all r=0.9")
SWEEP_TIMEOUT=90 gpu_sweep old "$BIN/old" "${arms[@]}"
SWEEP_TIMEOUT=120 gpu_sweep new "$BIN"
CLEANGATE_ACC_GEMM_WIDE=0 SWEEP_TIMEOUT=90 gpu_sweep narrow "$BIN" "${arms[@]}"
echo "---- accumulating GEMM tuning, new (candidates (the heuristic's own), heuristic ms, best ms (rank; id tile split cluster))"
grep -E "Accumulate" "$OUT/sweep_new.log" | head -40
for b in old new; do
  bin="$BIN"; [ "$b" = old ] && bin="$BIN/old"
  [ "$(cap_left)" -gt 60 ] || break
  gpu_mark "demo $b"
  timeout 90 "$bin/cleangate" demo --model synthetic:oft-7b --device cuda --preset vc+refresh --chunks 60 \
    --episodes 1 --status-interval-s 0 --wait event --client-wait event --metrics-out "$OUT/demo_$b.json" \
    > "$OUT/demo_$b.log" 2>&1
  rcs="$rcs demo_$b=$?"
  echo "---- demo $b, vc+refresh, --wait event at $(el) s"
  grep -E "^(round_trip|queue|serve|upload|vision|llm|head|refresh) |^chunks" "$OUT/demo_$b.log" | head -12
done
[ "$(cap_left)" -gt 85 ] && gpu_rollout_short new "$BIN" 100 vc+refresh,vp+refresh,dense
[ "$(cap_left)" -gt 80 ] && gpu_rollout_short old "$BIN/old" 100 vc+refresh,vp+refresh,dense
gpu_clock_summary
echo "rc:$rcs total $(el) s"
