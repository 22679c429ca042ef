#!/usr/bin/env bash
# Session 4 (one call, most important first, since a cold start costs minutes of the budget and a call may
# be cut at 600 s): the CUDA tests on the new binaries (.gpubin/bins.tar.xz), the dense serve of the old
# binaries (.gpubin/old.tar.xz: session 3's measured 92d88da) and the new dense + sparse sweep
# (oft_serve_gpu --sweep), the PyTorch baseline on the same card, the in-rollout benchmark (5 arms, 300 serves
# per arm), then the flash configurations' check and timings (cuda_check --flash-variants) and, with time
# left, the per-kernel profile.
#   run(command="bash benches/gpu/s4a.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s4a
t0=$(date +%s)
el() { echo $(( $(date +%s) - t0 )); }
gpu_tests
echo "tests done at $(el) s"
if [ -d "$BIN/old" ]; then
  timeout 90 "$BIN/old/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_old.log" 2>&1
  echo "---- old binaries (92d88da), dense (rc $?)"; grep -vE "loading .*%" "$OUT/serve_old.log" | tail -9
fi
timeout 150 "$BIN/oft_serve_gpu" --runs "${RUNS:-20}" --warmup 3 --sweep > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- new binaries, dense + sweep"; grep -vE "loading .*%" "$OUT/sweep.log" | tail -32
echo "serves done at $(el) s"
if [ "${SKIP_TORCH:-0}" != 1 ]; then
  timeout 150 python3 benches/gpu/torch_baseline.py --iters 30 --json "$OUT/torch_baseline.json" > "$OUT/torch.log" 2>&1
  rcs="$rcs torch=$?"
  echo "---- PyTorch baseline (same card)"; tail -12 "$OUT/torch.log"
  echo "torch done at $(el) s"
fi
left=$(( ${CAP:-580} - 60 - $(el) ))
[ "$left" -gt 240 ] && left=240
if [ "$left" -gt 60 ]; then
  ROLLOUT_TIMEOUT=$left gpu_rollout 300 240 --arms "${ARMS:-vc+refresh,vp+refresh,dense,vc,vp}"
  echo "rollout done at $(el) s"
fi
left=$(( ${CAP:-580} - $(el) ))
if [ "$left" -gt 30 ]; then
  timeout "$left" "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
  rcs="$rcs variants=$?"
  grep -E "^flash|^attention|differ|error" "$OUT/flash_variants.log" | head -48
fi
# With time left: the dense serve with other flash configurations (their kernels are in the cache by now).
for v in ${VARIANTS:-v3 v2}; do
  left=$(( ${CAP:-580} + 15 - $(el) ))
  [ "$left" -gt 35 ] || break
  CLEANGATE_FLASH=$v timeout "$left" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_$v.log" 2>&1
  echo "---- new binaries, CLEANGATE_FLASH=$v, dense (rc $?)"; grep -vE "loading .*%" "$OUT/serve_$v.log" | tail -9
done
echo "rc:$rcs total $(el) s"
