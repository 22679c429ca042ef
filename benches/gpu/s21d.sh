#!/usr/bin/env bash
# Session 21's last call (H100): the retired KV base freed on the refresh worker instead of at the chunk boundary
# on the serve thread. Under reuse every swapped-in refresh replaced the active base there, and dropping it freed
# 64 device buffers (32 layers × K and V, one cuMemFreeAsync each) before the serve's first launch. s21a's rollout
# had vc+refresh's serve 0.15 ms above the sum of its stages (dense: 0.05). .gpubin: bins.tar.xz = this commit,
# old.tar.xz = ac6757c's. In order:
#   1. the refresh_engine CUDA tests (retired_kv_bases_are_freed_by_the_refresh_worker among them);
#   2. vc+refresh in rollout, 150 serves, new / old alternated twice while CAP allows.
# Predicted: vc+refresh A p50 −0.05 to −0.15 ms, refresh p99 within ±0.2 ms (the frees move onto its thread).
# Logs packed in $OUT/s21d.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=225 bash benches/gpu/s21d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s21d
gpu_setup s21d
CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/refresh_engine_tests" --test-threads 1 > "$OUT/refresh_engine_tests.log" 2>&1
rcs="$rcs refresh_engine=$?"
grep -hE "^test result|FAILED|panicked at" "$OUT/refresh_engine_tests.log"
for round in 1 2; do
  for b in new old; do
    [ "$(cap_left)" -gt 45 ] || break 2
    bin="$BIN"; [ "$b" = old ] && bin="$BIN/old"
    gpu_rollout_short "${b}_$round" "$bin" 150 vc+refresh
  done
done
echo "rc:$rcs total $(el) s"
