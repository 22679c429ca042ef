#!/usr/bin/env bash
# Session 5, last call: the CUDA tests, the previous binaries' dense serve (.gpubin/old.tar.xz) against the new
# dense + sparse sweep, the GEMM tuning report (CLEANGATE_GEMM_TUNE=1), the PyTorch baseline, the flash
# configurations at the OFT shapes, then (unless ROLLOUT=0) the in-rollout benchmark with the time left under
# CAP (refresh arms first; each arm of 300 serves ≈ 75 s). s5b.sh runs this with ROLLOUT=0, then ncu.
#   run(command="CAP=490 bash benches/gpu/s5c.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s5c
gpu_tests
echo "tests done at $(el) s"
gpu_dense_old
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/serve_new.log" 2>&1
echo "---- new binaries, dense + sweep (rc $?)"; grep -vE "loading .*%|^oft|L = |host prep|total " "$OUT/serve_new.log" | tail -28
CLEANGATE_GEMM_TUNE=1 timeout 120 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_tune.log" 2>&1
echo "---- new, CLEANGATE_GEMM_TUNE=1 (rc $?)"; grep -vE "loading .*%|^oft|L = |host prep|total |achieved" "$OUT/serve_tune.log" | tail -30
gpu_torch
timeout 100 "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
rcs="$rcs variants=$?"
echo "---- flash configurations (v2 = 4 warps, v3 = 8, v4 = 5; default = the launcher's choice)"
grep -E "^flash (v2|v3|v4|default)|differ|error" "$OUT/flash_variants.log" | sed -E 's/ +min [0-9.]+ ms//; s/ +[0-9.]+ TFLOP\/s//; s/\(attention_flash_/(/; s/ of ([0-9]) warps/x\1w/' | cut -c1-120 | head -24
echo "measurements done at $(el) s"
left=$(( ${CAP:-560} - 10 - $(el) ))
if [ "${ROLLOUT:-1}" != 0 ] && [ "$left" -gt 90 ]; then
  ROLLOUT_TIMEOUT=$left gpu_rollout 300 "$left" --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}" | tail -14
fi
echo "rc:$rcs total $(el) s"
