#!/usr/bin/env bash
# Session 32 (H100): c99b22f's review mend (LayerNorm's squared-deviation pass as one helper, the same arithmetic) on a
# card: the kernels' CUDA tests and the four service suites, then the target arms once (the vision search on).
#   run(command="bash benches/gpu/s32e.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s32e
gpu_setup s32e
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
SUITE_TIMEOUT=90 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -14
SWEEP_TIMEOUT=80 gpu_sweep final "$BIN" "${TARGET_ARMS[@]}" > /dev/null
grep -E "cleangate: vision stage|^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_final.log" | cut -c1-110
echo "rc:$rcs total $(el) s"
