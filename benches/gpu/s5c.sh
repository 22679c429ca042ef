#!/usr/bin/env bash
# Session 5, last call (one start left in the device budget): s5b.sh's measurements without the profile, then
# the in-rollout benchmark with the time left under CAP (refresh arms first; each arm of 300 serves ≈ 75 s).
#   run(command="CAP=560 bash benches/gpu/s5c.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s5c
t0=$(date +%s)
el() { echo $(( $(date +%s) - t0 )); }
gpu_tests
echo "tests done at $(el) s"
if [ -d "$BIN/old" ]; then
  timeout 90 "$BIN/old/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_old.log" 2>&1
  echo "---- old binaries (a36129a), dense (rc $?)"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_old.log"
fi
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/serve_new.log" 2>&1
echo "---- new binaries, dense + sweep (rc $?)"; grep -vE "loading .*%|^oft|L = |host prep|total " "$OUT/serve_new.log" | tail -28
CLEANGATE_GEMM_TUNE=1 timeout 120 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_tune.log" 2>&1
echo "---- new, CLEANGATE_GEMM_TUNE=1 (rc $?)"; grep -vE "loading .*%|^oft|L = |host prep|total |achieved" "$OUT/serve_tune.log" | tail -30
timeout 150 python3 benches/gpu/torch_baseline.py --iters 30 --json "$OUT/torch_baseline.json" > "$OUT/torch.log" 2>&1
rcs="$rcs torch=$?"
echo "---- PyTorch baseline (same card)"; grep -E "eager \(all|cuda-graph" "$OUT/torch.log"
timeout 100 "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
rcs="$rcs variants=$?"
echo "---- flash configurations (v2 = 4 warps, v3 = 8, v4 = 5; default = the launcher's choice)"
grep -E "^flash (v2|v3|v4|default)|differ|error" "$OUT/flash_variants.log" | sed -E 's/ +min [0-9.]+ ms//; s/ +[0-9.]+ TFLOP\/s//; s/\(attention_flash_/(/; s/ of ([0-9]) warps/x\1w/' | cut -c1-120 | head -24
echo "measurements done at $(el) s"
left=$(( ${CAP:-560} - 10 - $(el) ))
if [ "$left" -gt 90 ]; then
  ROLLOUT_TIMEOUT=$left gpu_rollout 300 "$left" --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}" | tail -14
fi
echo "rc:$rcs total $(el) s"
