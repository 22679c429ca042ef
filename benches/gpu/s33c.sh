#!/usr/bin/env bash
# Session 33 (H100): the final code (the ViTs' TMA attention, the key split by default). (1) the four service CUDA
# suites (the embedding graph on the new default); (2) the target arms, main before this session (old: a49778a) then
# the final code, one process each; (3) issue 6's full sweep (one process). s33d runs issue 7's rollout right after.
#   PREP_NAME=old on a49778a, then CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh on the final code
#   run(command="CAP=250 bash benches/gpu/s33c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s33c
gpu_setup s33c
SUITE_TIMEOUT=90 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -10
echo "tests done at $(el) s"
case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
for v in old new; do
  bin="$BIN"; [ "$v" = old ] && bin="$BIN/old"
  SWEEP_TIMEOUT=90 gpu_sweep "$v" "$bin" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v"; grep -E "^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
[ "$(cap_left)" -gt 90 ] && SWEEP_TIMEOUT=$(( $(cap_left) - 5 )) gpu_sweep full "$BIN" | grep -vE "^  (vision|llm|head|serve) "
echo "rc:$rcs total $(el) s"
