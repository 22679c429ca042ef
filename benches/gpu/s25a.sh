#!/usr/bin/env bash
# Ran in session 26 on an H100 (benches/RESULTS.md, session 26; logs in benches/gpu/logs_s26/s25a/).
# Written in session 25 and not run: no H100 or H200 could be had all session (every start refused or the machine
# taken back mid-call). The A/B of that session's decoder changes, this commit's binaries (bins.tar.xz) against
# 50d5480's (old.tar.xz):
#   1. every CUDA test (the last layer past its attention computes only the output rows: the head rows of a serve,
#      none for a refresh, `LlmPlan::outputs`; the GEMM widening modes);
#   2. issue 6's target rows (dense, vc+refresh, vp+refresh, delete / reuse × primary / all at r = 0.9): old, new (the
#      whole sweep), then new with CLEANGATE_TRIM_OUTPUTS=0 (every row to the end, as before), with
#      CLEANGATE_ACC_GEMM_WIDE=0 (the heuristic's own candidates only) and with CLEANGATE_ACC_GEMM_WIDE=cluster (their
#      cluster-shape copies instead of the wide search).
# Short on purpose (the machine was taken back mid-call twice: nothing comes back then). s25c.sh is the rest.
# Logs packed in $OUT/s25a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=380 bash benches/gpu/s25a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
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
CLEANGATE_TRIM_OUTPUTS=0 SWEEP_TIMEOUT=90 gpu_sweep untrimmed "$BIN" "${arms[@]}"
CLEANGATE_ACC_GEMM_WIDE=0 SWEEP_TIMEOUT=90 gpu_sweep narrow "$BIN" "${arms[@]}"
CLEANGATE_ACC_GEMM_WIDE=cluster SWEEP_TIMEOUT=90 gpu_sweep cluster "$BIN" "${arms[@]}"
for v in new narrow cluster; do
  echo "---- accumulating GEMM tuning, $v (candidates (the heuristic's own), heuristic ms, best ms (rank; id tile split cluster))"
  grep -E "Accumulate" "$OUT/sweep_$v.log" | head -24
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
