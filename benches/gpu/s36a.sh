#!/usr/bin/env bash
# Session 36, one call on an H100 for the H100 targets of issues 6 and 7 and the decoder's one-copy inputs (49c6112,
# not yet run on a card): (1) the CUDA tests (skip_mechanisms, refresh_engine, cuda_graphs: they run the one-copy
# inputs; no timing if one fails); (2) issue 7's rollout, the five arms in one run (300 serves an arm, W = 400 ms,
# contention phase); (3) issue 6's full sweep; (4) the target arms' sweep new / old / new (old = 6558575, the commit
# before the one-copy inputs; one process each) with the time left. Predicted: the decoder wait of vc and vp in
# rollout 0.1–0.3 ms lower than s35c's (0.49 / 1.8 on an H200), vc+refresh's 0.02–0.05 ms lower on slow hosts.
# The binaries are ee4b749's or later: the full sweep's reuse all r = 0.97 runs unsplit on the TMA kernels
# (splits_unless_tma); predicted LLM −0.35 to −0.5 ms (H100 s34b 6.82, H200 s35c 5.18), below r = 0.9's.
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh   # new, into .gpubin/bins.tar.xz
#   (worktree of 6558575) CARGO_TARGET_DIR=<its own> PREP_NAME=old bash benches/gpu/prep_cuda_check.sh; cp it to .gpubin/old.tar.xz
#   run(command="CAP=575 bash benches/gpu/s36a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s36a
gpu_setup s36a
gpu_tests_decoder
gpu_tests_gpu_resize  # session 37's GPU resize (off by default): its tests, ≈ 10 s; a failure stops nothing
gpu_clock_start
CAP=$(( ${CAP:-575} - 110 )) gpu_rollout_arms
[ "$(cap_left)" -gt 45 ] && SWEEP_TIMEOUT=45 gpu_sweep full "$BIN" | grep -vE "^  (vision|llm|head|serve) "
gpu_sweep_ab 27
[ "$(cap_left)" -gt 27 ] && SWEEP_TIMEOUT=27 gpu_sweep new2 "$BIN" "${TARGET_ARMS[@]}" > /dev/null \
  && grep -E "^  (arm|dense|vc|vp|reuse|delete)" "$OUT/sweep_new2.log" | cut -c1-130
gpu_clock_summary
echo "rc:$rcs total $(el) s"
