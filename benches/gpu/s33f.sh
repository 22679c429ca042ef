#!/usr/bin/env bash
# Session 33: the final code's CUDA tests on whatever sm_90 card is lent (no H100 could be had for s33e): the kernels'
# `tma` tests (every decoder and vision TMA kernel against the mma.sync one, after 159f5c5's shared helpers) and the
# four service suites; then the target arms, old (1d5410a: the search by wall time) and new (159f5c5), twice, one
# process each, with the time left (numbers for this card only).
#   run(command="CAP=220 bash benches/gpu/s33f.sh", carry=[".gpubin"], kind="nvidia-h200")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s33f
gpu_setup s33f
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
SUITE_TIMEOUT=90 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -12
echo "tests done at $(el) s"
case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
for round in 1 2; do
  for v in old new; do
    [ "$(cap_left)" -gt 30 ] || break
    bin="$BIN"; [ "$v" = old ] && bin="$BIN/old"
    SWEEP_TIMEOUT=$(( $(cap_left) - 3 < 60 ? $(cap_left) - 3 : 60 )) gpu_sweep "${v}$round" "$bin" "${TARGET_ARMS[@]}" > /dev/null
    echo "== $v$round at $(el) s: $(grep -h "cleangate: vision stage" "$OUT/sweep_${v}$round.log" | sed 's/cleangate: //')"
    grep -E "^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_${v}$round.log" | cut -c1-110
  done
done
echo "rc:$rcs total $(el) s"
