#!/usr/bin/env bash
# Written in session 26 for the next lease (H100), this tree's binaries (bins.tar.xz: the `cluster` widening default)
# against 50d5480's (old.tar.xz, before the output-row trim):
#   1. the kernels, parity and cuda_graphs CUDA tests (the default's candidate list changed);
#   2. issue 6/7's target arms: the default (`cluster`) and CLEANGATE_ACC_GEMM_WIDE=0 alternated twice (session 26 ran
#      `cluster` once: −0.06 to −0.09 ms of the primary-only arms' LLM stage against `0` and `all`);
#   3. CLEANGATE_EMBED_ROWS_EARLY=0 twice (the embedding graph's proprio, text and action-slot rows after the projector,
#      as before session 26, against before the backbones' join: the vision stage, predicted −0.03 to −0.04 ms);
#   4. the self-harvesting baselines vc and vp in short rollouts, new then old (their LLM stage read 0.5 ms slower in
#      session 26's five-arm rollout than in session 24's, with no old-binary run to compare on the same machine).
# Logs packed in $OUT/s27a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=390 bash benches/gpu/s27a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s27a
gpu_setup s27a
gpu_tests_core
gpu_clock_start
for round in 1 2; do
  [ "$(cap_left)" -gt 40 ] && SWEEP_TIMEOUT=45 gpu_sweep "cluster$round" "$BIN" "${TARGET_ARMS[@]}"
  [ "$(cap_left)" -gt 40 ] && CLEANGATE_ACC_GEMM_WIDE=0 SWEEP_TIMEOUT=45 gpu_sweep "narrow$round" "$BIN" "${TARGET_ARMS[@]}"
done
# The embedding graph's rows without views before the join (default) or after the projector (as before): vision
# stage, 2 runs off against the 4 above (the GEMM widening does not touch the vision GEMMs).
for round in 1 2; do
  [ "$(cap_left)" -gt 40 ] && CLEANGATE_EMBED_ROWS_EARLY=0 SWEEP_TIMEOUT=45 gpu_sweep "late$round" "$BIN" "${TARGET_ARMS[@]}"
done
for v in cluster1 narrow1; do
  echo "---- accumulating GEMM tuning, $v (candidates (the heuristic's own), heuristic ms, best ms (rank; id tile split cluster))"
  grep -E "Accumulate" "$OUT/sweep_$v.log" | head -12
done
[ "$(cap_left)" -gt 95 ] && gpu_rollout_short new "$BIN" 100 vc,vp
[ "$(cap_left)" -gt 95 ] && gpu_rollout_short old "$BIN/old" 100 vc,vp
gpu_clock_summary
echo "rc:$rcs total $(el) s"
