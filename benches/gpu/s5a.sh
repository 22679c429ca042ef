#!/usr/bin/env bash
# Session 5, first call: the CUDA tests on the current binaries (.gpubin/bins.tar.xz), the dense serve and the
# sparse sweep (oft_serve_gpu --sweep), the PyTorch baseline on the same card, then, with the time left, the
# per-kernel profile of one dense serve (profile.sh: ncu) — where the time goes now, for the next commits.
# CAP bounds the whole call (the device tool cuts at 600 s).
#   run(command="CAP=560 bash benches/gpu/s5a.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s5a
t0=$(date +%s)
el() { echo $(( $(date +%s) - t0 )); }
gpu_tests
echo "tests done at $(el) s"
timeout 150 "$BIN/oft_serve_gpu" --runs "${RUNS:-20}" --warmup 3 --sweep > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- dense + sweep"; grep -vE "loading .*%" "$OUT/sweep.log" | tail -32
echo "serves done at $(el) s"
if [ "${SKIP_TORCH:-0}" != 1 ]; then
  timeout 150 python3 benches/gpu/torch_baseline.py --iters 30 --json "$OUT/torch_baseline.json" > "$OUT/torch.log" 2>&1
  rcs="$rcs torch=$?"
  echo "---- PyTorch baseline (same card)"; tail -12 "$OUT/torch.log"
  echo "torch done at $(el) s"
fi
left=$(( ${CAP:-560} - $(el) ))
if [ "$left" -gt 60 ]; then
  echo "---- per-kernel profile (ncu, ${left} s left)"
  OUT="$OUT/profile" PROFILE_TIMEOUT=$(( left - 15 )) bash benches/gpu/profile.sh 2>&1 | tail -34
fi
echo "rc:$rcs total $(el) s"
