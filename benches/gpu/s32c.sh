#!/usr/bin/env bash
# Session 32 (H100): SwiGLU's gate with the fast exponential and division for bf16 (common.cuh cg_silu), on top of
# s32a's three changes. (1) the kernels' CUDA tests and the four service suites; (2) the target arms, s32a's new
# binaries ("old" here) then these, one process each, the vision search on; (3) issue 6's full sweep (one process);
# (4) issue 7's rollout, the two refresh arms (W = 400 ms, 300 serves an arm), with the time left.
#   mv .gpubin/bins.tar.xz .gpubin/old.tar.xz; CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=400 bash benches/gpu/s32c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s32c
gpu_setup s32c
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
SUITE_TIMEOUT=90 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -14
echo "tests done at $(el) s"
case "$rcs" in *=[1-9]*) echo "a test failed: no timing"; echo "rc:$rcs total $(el) s"; exit 1 ;; esac
for v in old new; do
  bin="$BIN"; [ "${v#old}" != "$v" ] && bin="$BIN/old"
  SWEEP_TIMEOUT=90 gpu_sweep "$v" "$bin" "${TARGET_ARMS[@]}" > /dev/null
  echo "== $v"; grep -E "^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$v.log" | cut -c1-110
done
[ "$(cap_left)" -gt 280 ] && SWEEP_TIMEOUT=80 gpu_sweep full "$BIN" | grep -vE "^  (vision|llm|head|serve) "
gpu_clock_start
ARMS="vc+refresh,vp+refresh" gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
