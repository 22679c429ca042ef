#!/usr/bin/env bash
# Session 31 (H100): RoPE inside the TMA flash kernels (CLEANGATE_ROPE_FUSE=1: the decoder's unprobed, uncollected
# layers skip qkv_rope_inplace and the kernel rotates Q and the fresh K tiles in shared memory from a (cos, sin) table).
# (1) the kernels' flash_tma CUDA test (the RoPE cases against qkv_rope_inplace + the mma.sync kernel), the service's
# CUDA suites with the fusion on; (2) the sweep's target arms: default, fuse, default, fuse; (3) issue 6's full sweep
# (one process) with the default.
#   run(command="CAP=420 bash benches/gpu/s31e.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s31e
gpu_setup s31e
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 tma > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels_tma=$?"
CLEANGATE_ROPE_FUSE=1 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -14
echo "tests done at $(el) s"
for v in 0 1 0b 1b; do
  [ "$(cap_left)" -gt 110 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_ROPE_FUSE=${v%b} SWEEP_TIMEOUT=75 gpu_sweep "rope$v" "$BIN" "${TARGET_ARMS[@]}" > /dev/null
  echo "== rope fuse $v"; grep -E "^  (llm|serve) |^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_rope$v.log" | cut -c1-110
done
[ "$(cap_left)" -gt 70 ] && SWEEP_TIMEOUT=$(( $(cap_left) - 5 )) gpu_sweep default "$BIN" | grep -vE "^  (vision|llm|head|serve) "
echo "rc:$rcs total $(el) s"
