#!/usr/bin/env bash
# Session 7, fourth call (H100): the CUDA tests that cover the changed kernels (kernels unit tests; parity and
# cuda_graphs: residual_layernorm with its first chunk in registers, qkv_rope_inplace with the early loads);
# the dense serve of the new binaries and of 8148910's (.gpubin/old.tar.xz) alternated twice in one call (the
# stage moves ±0.2 ms between processes); then the dense serve + sparse sweep of the new binaries.
#   run(command="CAP=400 bash benches/gpu/s7d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s7d
gpu_tests_core
echo "tests done at $(el) s"
gpu_dense new1 "$BIN"
[ -d "$BIN/old" ] && gpu_dense old1 "$BIN/old"
gpu_dense new2 "$BIN"
[ -d "$BIN/old" ] && gpu_dense old2 "$BIN/old"
t=$(( ${CAP:-400} - 5 - $(el) )); [ "$t" -lt 30 ] && t=30
timeout "$t" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/serve_sweep.log" 2>&1
echo "---- new binaries, dense + sweep (rc $?) at $(el) s"
grep -vE "loading .*%|^oft|L = |host prep|total |GEMM tuning|^    +[0-9]+ ×" "$OUT/serve_sweep.log" | tail -26
echo "rc:$rcs total $(el) s"
