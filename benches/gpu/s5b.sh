#!/usr/bin/env bash
# Session 5, second call: the CUDA tests on the new binaries (ViT attention reads q/k/v in place, the GEMM
# tuning report), the dense serve of the previous binaries (.gpubin/old.tar.xz = a36129a) against the new
# ones with and without CLEANGATE_GEMM_TUNE=1 (32 candidates per shape, L2-flushed timing; the table shows
# which shapes a non-first candidate wins), the flash configurations at the OFT shapes (5-warp kernel and the
# new chooser), then Nsight Compute's stall and pipe sections for the dense LLM
# flash launch (605 × 605, 32 heads, d 128) — what the next flash kernel must change.
#   run(command="bash benches/gpu/s5b.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s5b
t0=$(date +%s)
el() { echo $(( $(date +%s) - t0 )); }
gpu_tests
echo "tests done at $(el) s"
if [ -d "$BIN/old" ]; then
  timeout 90 "$BIN/old/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_old.log" 2>&1
  echo "---- old binaries (a36129a), dense (rc $?)"; grep -E "vision|llm|head|serve" "$OUT/serve_old.log" | grep -v loading
fi
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/serve_new.log" 2>&1
echo "---- new binaries, dense + sweep (rc $?)"; grep -vE "loading .*%" "$OUT/serve_new.log" | tail -30
CLEANGATE_GEMM_TUNE=1 timeout 120 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_tune.log" 2>&1
echo "---- new binaries, CLEANGATE_GEMM_TUNE=1, dense (rc $?)"; grep -vE "loading .*%" "$OUT/serve_tune.log" | grep -vE "^oft|L = " | tail -34
timeout 150 python3 benches/gpu/torch_baseline.py --iters 30 --json "$OUT/torch_baseline.json" > "$OUT/torch.log" 2>&1
rcs="$rcs torch=$?"
echo "---- PyTorch baseline (same card)"; tail -7 "$OUT/torch.log"
echo "serves done at $(el) s"
timeout 120 "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
rcs="$rcs variants=$?"
echo "---- flash configurations (v2 = 4 warps, v3 = 8, v4 = 5; default = the launcher's choice)"
grep -E "^flash|differ|error" "$OUT/flash_variants.log" | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-150 | head -40
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
timeout 60 "$NCU" -k regex:attention_flash_w5_bf16_d128 -s 2 -c 1 --section SpeedOfLight --section Occupancy \
  --section LaunchStats --section WarpStateStats --section SchedulerStats --section ComputeWorkloadAnalysis \
  --section MemoryWorkloadAnalysis "$BIN/cuda_check" --flash-variants > "$OUT/ncu_flash.log" 2>&1
echo "---- ncu, attention_flash_w5_bf16_d128 (rc $?)"
grep -vE "^==PROF==|^\s*$|^\s*-+\s*$|^\s*-{5,}" "$OUT/ncu_flash.log" | grep -vE "^\s+(OPT|INF|WRN)|^\s{10,}[a-z]" | sed -n '/attention_flash/,$p' | cut -c1-110 | head -70
left=$(( ${CAP:-400} - $(el) ))
if [ "$left" -gt 60 ]; then
  echo "---- per-kernel profile of one dense serve (ncu, ${left} s left)"
  OUT="$OUT/profile" PROFILE_TIMEOUT=$(( left - 15 )) bash benches/gpu/profile.sh 2>&1 | tail -36
fi
echo "rc:$rcs total $(el) s"
