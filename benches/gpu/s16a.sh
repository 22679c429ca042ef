#!/usr/bin/env bash
# Session 16: the key-group flash kernels (attention_flash.cu KG = 2: two groups of 4–6 warps per block, each
# walking half the key tiles, merged in shared memory). Its H200 run (session 16, binaries of 05521b3) had them
# off by default, so `=1` put them in the ViTs too; since abac6a9 they are the decoder's default and the
# graph-captured ViTs never take them, so on newer binaries `=0` / `=1` compares one group everywhere with the
# default.
#   1. core CUDA tests (kernels incl. flash_split's two key-group tests at the OFT shapes, parity, cuda_graphs);
#   2. issue 6's sweep with the groups off, then on (one process each, 20 runs 20 ms apart);
#   3. skip_mechanisms and refresh_engine with the groups on;
#   4. issue 7's five arms in rollout (W = 400 ms, 150 chunks per controller, two controllers: 300 serves an arm)
#      with the groups as the sweep preferred (the sum of the six r = 0.9 rows' p50s), if 330 s are left;
#   5. the flash table's default and key-group rows (cuda_check --flash-variants; every shape, one launch each)
#      in the time left (≥ 90 s). CAP=570 fits all five (≈ 40 + 55 + 40 + 330 + 100 s).
# Predicted (from the flash table's per-launch times, session 10, and ≈ 1 block an SM): ViT attention 17 → 11–13 µs
# (vision −0.1 to −0.2 ms); the 375-row decoder launch 30–35 → 22–27 µs (LLM −0.2 to −0.3 ms at delete primary);
# 375 + 230 (reuse primary) 46 → 30–35 µs (LLM −0.35 to −0.5); dense unchanged (605 rows take no group kernel).
# Measured (H200, session 16, steps 1–3 only): decoder −0.05 to −0.13 ms at 375 rows, −0.39 at 145 + 460;
# vision +0.06 ms (so the ViTs opt out). benches/RESULTS.md, session 16.
#   run(command="CAP=570 bash benches/gpu/s16a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s16a
gpu_tests_core
gpu_clock_start
for g in 0 1; do
  gpu_mark "sweep groups=$g"
  CLEANGATE_FLASH_GROUPS=$g timeout 110 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 > "$OUT/sweep_g$g.log" 2>&1
  rcs="$rcs sweep_g$g=$?"
  echo "---- dense + sweep, CLEANGATE_FLASH_GROUPS=$g, at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete|vc|vp)" "$OUT/sweep_g$g.log"
done
# The six r = 0.9 rows' p50 sum, each way (a missing row counts 1000 ms: a failed process never wins).
rows='^  (vc\+refresh|vp\+refresh|delete primary|reuse primary|delete all|reuse all) r=0\.9 +[0-9]'
sum() { grep -E "$rows" "$1" 2>/dev/null | awk '{for(i=1;i<=NF;i++) if($i ~ /^r=/){print $(i+2); break}}' \
  | awk '{s+=$1; n++} END {printf "%.3f", (n==6 ? s : 1000 + s)}'; }
s0=$(sum "$OUT/sweep_g0.log"); s1=$(sum "$OUT/sweep_g1.log")
win=$(awk -v a="$s0" -v b="$s1" 'BEGIN {print (b < a) ? 1 : 0}')
echo "---- r = 0.9 rows' p50 sum: groups off $s0 ms, on $s1 ms -> rollout with CLEANGATE_FLASH_GROUPS=$win"
if [ "$(cap_left)" -gt 70 ]; then
  CLEANGATE_FLASH_GROUPS=1 gpu_tests_sparse
fi
export CLEANGATE_FLASH_GROUPS=$win
if [ "$(cap_left)" -gt 330 ]; then
  CHUNKS=150 gpu_rollout_arms
else
  echo "---- rollout skipped: $(cap_left) s left"
fi
gpu_clock_summary
# The flash table last (per-launch times and the group kernels' registers), in what time is left.
if [ "$(cap_left)" -gt 90 ]; then
  FLASH_TIMEOUT=$(( $(cap_left) - 5 )) gpu_flash_table "default"
  grep -E "^flash groups" "$OUT/flash_variants.log" | sed -E 's/ +min [0-9.]+ ms//; s/combine in shared memory/smem/; s/\(?attention_flash_/(/' | cut -c1-200
fi
echo "rc:$rcs total $(el) s"
