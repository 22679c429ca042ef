#!/usr/bin/env bash
# Session 21's tables call (H100), this commit's binaries: the vision and head graphs launch with programmatic
# dependent launch by default now (s20b), the KV-base prestage is on by default (s20a). In order:
#   1. every CUDA test body (kernels, parity, cuda_graphs, skip_mechanisms, refresh_engine) with the new defaults;
#   2. issue 6's sweep with the defaults, then with CLEANGATE_PDL=0 (the previous default), one process each;
#   3. issue 7's five arms in rollout, 300 serves an arm, and the contention phase of the two refresh arms.
# Predicted against s20b's PDL-off rows on the same kind of card: serve p50 −0.03 to −0.08 ms; the targets stay
# missed (delete primary r = 0.9 ≈ 11.6, vc+refresh ≈ 12.3 ms). Logs packed in $OUT/s21a.tar.xz, printout
# $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s21a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s21a
gpu_setup s21a
gpu_tests
gpu_clock_start
gpu_sweep default "$BIN"
CLEANGATE_PDL=0 gpu_sweep pdl_off "$BIN" > /dev/null
grep -E "^  (dense|vc\+refresh|vp\+refresh|delete primary r=0.9 |reuse primary r=0.9 |delete all r=0.9 |reuse all r=0.9 )" \
  "$OUT/sweep_pdl_off.log" | sed 's/^/  PDL off: /'
gpu_rollout_and_close 400 220
