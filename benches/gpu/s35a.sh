#!/usr/bin/env bash
# Session 35 (H100): the layer before the skip layer trimmed to the kept rows past its attention
# (`SkipPlan::trim_before`, default on; CLEANGATE_TRIM_BEFORE_SKIP=0 the A/B switch, one binary). (1) CUDA tests:
# skip_mechanisms (the trimmed plan against the untrimmed one; the deferred pruner serve, whose two graphs now cut
# the trimmed layer after its attention), refresh_engine, cuda_graphs; no timing if one fails. (2) The target arms'
# sweep on / off / on / off, one process each. (3) The two refresh arms in rollout (100 serves an arm, W = 400 ms,
# no contention phase), on / off, with the decoder's wait for the host.
# Predicted: LLM −0.05 to −0.07 ms for vc+refresh (layer 1), vp+refresh and delete p = 3 (layer 2); nothing for
# the arms that skip from layer 0; no decoder wait for vp+refresh above ≈ 0.05 ms (its host pick now has layers
# 0–1 and layer 2's attention to hide behind instead of layers 0–2).
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=330 bash benches/gpu/s35a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s35a
gpu_setup s35a
for t in skip_mechanisms refresh_engine cuda_graphs; do
  CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/${t}_tests" --test-threads 1 > "$OUT/${t}_tests.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log | head
case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
gpu_clock_start
for v in on off on2 off2; do
  [ "$(cap_left)" -gt 40 ] || break
  trim=1; case $v in off*) trim=0 ;; esac
  CLEANGATE_TRIM_BEFORE_SKIP=$trim SWEEP_TIMEOUT=40 gpu_sweep "$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== sweep trim $v at $(el) s"
  grep -E "^  (arm|dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-130
done
for v in on off; do
  [ "$(cap_left)" -gt 75 ] || break
  trim=1; [ $v = off ] && trim=0
  gpu_mark "rollout_$v"
  CLEANGATE_TRIM_BEFORE_SKIP=$trim timeout 75 "$BIN/rollout_gpu" --chunks 100 --contention-chunks 0 --window-ms 400 \
    --episode 50 --arms vc+refresh,vp+refresh > "$OUT/rollout_$v.log" 2>&1
  rcs="$rcs rollout_$v=$?"
  echo "== rollout trim $v at $(el) s"
  grep -E "^  (vc|vp)|stage p50" "$OUT/rollout_$v.log" | cut -c1-170
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
