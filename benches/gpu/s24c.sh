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
  DEMO_TIMEOUT=120 gpu_demo "$wait" "$BIN" "$wait"
done
CLEANGATE_UPLOAD_TRACE=1 SWEEP_TIMEOUT=120 gpu_sweep default "$BIN"
grep -E "upload trace" "$OUT/sweep_default.log"
gpu_clock_summary
echo "rc:$rcs total $(el) s"
