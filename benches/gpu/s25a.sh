#!/usr/bin/env bash
# Session 25, first call (H100). This commit's binaries (bins.tar.xz) against 50d5480's (old.tar.xz):
#   1. every CUDA test (the last layer past its attention computes only the output rows: the head rows of a
#      serve, none for a refresh; the accumulating GEMMs' timing adds cluster-shape copies of the heuristic's
#      candidates instead of session 23's wide set);
#   2. issue 6's target rows (dense, vc+refresh, vp+refresh, delete / reuse × primary / all at r = 0.9): old, then
#      new (the whole sweep), then new with CLEANGATE_ACC_GEMM_WIDE=0 (the heuristic's own candidates only);
# (Short calls: twice this session the machine was taken back mid-call, and nothing came back. s25c.sh is the rest.)
# Logs packed in $OUT/s25a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=300 bash benches/gpu/s25a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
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
gpu_clock_summary
echo "rc:$rcs total $(el) s"
