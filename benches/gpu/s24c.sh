#!/usr/bin/env bash
# Session 24, third call (H100), this commit's binaries:
#   1. every CUDA test (the skip warm-up of vp+refresh now captures the deferred graph pair even where its gate has
#      nothing to filter; the serve's small inputs go in one copy);
#   2. `cleangate demo` (vc+refresh, synthetic:oft-7b, 60 chunks at W = 400 ms) with --wait event and with --wait spin
#      --client-wait spin (the engine thread now busy-polls too);
#   3. issue 6's sweep with the upload trace on.
# Logs packed in $OUT/s24c.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=330 bash benches/gpu/s24c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s24c
gpu_setup s24c
gpu_tests
gpu_clock_start
for wait in event spin; do
  gpu_mark "demo $wait"
  timeout 120 "$BIN/cleangate" demo --model synthetic:oft-7b --device cuda --preset vc+refresh --chunks 60 \
    --episodes 1 --status-interval-s 0 --wait "$wait" --client-wait "$wait" --metrics-out "$OUT/demo_$wait.json" \
    > "$OUT/demo_$wait.log" 2>&1
  rcs="$rcs demo_$wait=$?"
  echo "---- demo, vc+refresh, --wait $wait (rc ${rcs##*=}) at $(el) s"
  grep -E "ready on|skip mode warmed|^(round_trip|queue|serve|upload|vision|llm|head|refresh) |^chunks" "$OUT/demo_$wait.log" | head -24
done
CLEANGATE_UPLOAD_TRACE=1 SWEEP_TIMEOUT=120 gpu_sweep default "$BIN"
grep -E "upload trace" "$OUT/sweep_default.log"
gpu_clock_summary
echo "rc:$rcs total $(el) s"
