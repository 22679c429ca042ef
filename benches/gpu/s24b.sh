#!/usr/bin/env bash
# Session 24, second call (H100): the skip warm-up with the prompt the sessions send, and where the upload stage goes.
#   1. the service test binaries' CUDA bodies (the skip warm-up test now warms the test's prompt; the lean
#      embedding test in cuda_graphs);
#   2. `cleangate demo` (vc+refresh, synthetic:oft-7b, 60 chunks at W = 400 ms): the warm-up now covers the
#      controller's prompt, so no serve should pay a capture;
#   3. three sweep arms with CLEANGATE_UPLOAD_TRACE=1 (host µs of each step before the vision graph's launch),
#      20 ms and 200 ms apart; then the same short rollout with the trace.
# Logs packed in $OUT/s24b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=420 bash benches/gpu/s24b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s24b
gpu_setup s24b
for t in parity cuda_graphs skip_mechanisms refresh_engine; do
  filter=""
  [ "$t" = parity ] && filter=parity_cuda
  CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 $filter > "$OUT/${t}_tests.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log | head -20
gpu_clock_start
gpu_mark demo
timeout 150 "$BIN/cleangate" demo --model synthetic:oft-7b --device cuda --preset vc+refresh --chunks 60 \
  --episodes 1 --status-interval-s 0 --metrics-out "$OUT/demo.json" > "$OUT/demo.log" 2>&1
rcs="$rcs demo=$?"
echo "---- demo, vc+refresh on synthetic:oft-7b (rc ${rcs##*=}) at $(el) s"
grep -vE "loading synthetic|^\s*$" "$OUT/demo.log" | tail -34
arms=(--arm dense --arm "delete primary r=0.9" --arm "vc+refresh r=0.9")
for gap in 20 200; do
  label="trace_gap${gap}"
  gpu_mark "$label"
  CLEANGATE_UPLOAD_TRACE=1 timeout 90 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms "$gap" \
    "${arms[@]}" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs $label=$?"
  echo "---- $label at $(el) s"; grep -E "^  (arm|dense|delete|vc|upload trace)" "$OUT/sweep_$label.log"
done
gpu_mark "rollout trace"
CLEANGATE_UPLOAD_TRACE=1 timeout 150 "$BIN/rollout_gpu" --chunks 100 --window-ms 400 --episode 50 \
  --arms vc+refresh,vp+refresh,dense --contention-chunks 0 > "$OUT/rollout_trace.log" 2>&1
rcs="$rcs rollout_trace=$?"
echo "---- rollout with the trace at $(el) s"; grep -E "^  (arm |vc|vp|dense)|A \(.*stage p50|upload trace" "$OUT/rollout_trace.log"
gpu_clock_summary
echo "rc:$rcs total $(el) s"
