#!/usr/bin/env bash
# Session 33 (H100): the vision search timed by the serve's own stage clock (GPU time of the vision stage) instead of
# the host's wall time around `embed`, and the TMA kernels' shared epilogue, merge and set-up (ft_store_o, ft_park /
# ft_merge, ft_init_barriers). (1) the kernels' `tma` CUDA tests (every decoder and vision TMA kernel against the
# mma.sync one); (2) the target arms, old (1d5410a) then new, one process each (what varied between processes in s33c
# was the search's picks: vision 2.45 against 2.56 ms in two processes of one binary); (3) issue 7's rollout on the
# new binaries (five arms, 300 serves each over two sessions, episodes of 50, then contention) with the time left.
#   mv .gpubin/bins.tar.xz .gpubin/old.tar.xz (1d5410a's); CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=470 bash benches/gpu/s33e.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
# Not run in session 33 (no H100 could be had, then the budget was spent): s33f and s33d ran its parts.
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s33e
gpu_setup s33e
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/kernels_tests.log" | head -6
case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
for round in 1; do
  for v in old new; do
    bin="$BIN"; [ "$v" = old ] && bin="$BIN/old"
    SWEEP_TIMEOUT=60 gpu_sweep "${v}$round" "$bin" "${TARGET_ARMS[@]}" > /dev/null
    echo "== $v$round at $(el) s: $(grep -h "cleangate: vision stage" "$OUT/sweep_${v}$round.log" | sed 's/cleangate: //')"
    grep -E "^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_${v}$round.log" | cut -c1-110
  done
done
gpu_clock_start
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
