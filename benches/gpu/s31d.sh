#!/usr/bin/env bash
# Session 31 (H100): the final code's record. (1) the service's CUDA suites; (2) issue 6's full sweep (dense, reuse and
# delete at r ∈ {0.5, 0.7, 0.9, 0.97}, both view sets, the two refresh presets; one process); (3) issue 7's rollout
# (five arms, 300 serves each, then contention), with the SM clock logged.
#   run(command="CAP=560 bash benches/gpu/s31d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s31d
gpu_setup s31d
for t in parity cuda_graphs skip_mechanisms refresh_engine; do
  filter=""
  [ "$t" = parity ] && filter=parity_cuda
  CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/${t}_tests" --test-threads 1 $filter > "$OUT/${t}_tests.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/{parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -12
SWEEP_TIMEOUT=160 gpu_sweep default "$BIN" | grep -vE "^  (vision|llm|head|serve) "
gpu_clock_start
gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
