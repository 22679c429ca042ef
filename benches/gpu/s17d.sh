#!/usr/bin/env bash
# Session 17, the one call when a machine comes late (what s17a + s17b would do, in order of need, cut by CAP):
#   1. core CUDA tests on the new binaries (bins.tar.xz: FL_BASE_TILES, f044436);
#   2. issue 6's sweep with the new binaries, then with the old (old.tar.xz: 194e343), one process each;
#   3. the flash kernels' SASS, one file each (decoder k2w6 / k2 / w8 d 128, ViT w8 d 64, d 80);
#   4. ncu (full set, clocks left alone) on the decoder's flash launches in flash_split's key-group test, if 70 s
#      are left;
#   5. issue 7's five arms in rollout with the new binaries (300 serves an arm), if 340 s are left;
#   6. the in-graph ViT GEMM tuning (--tune-vision 3), if 150 s are left.
# Predictions: s17b.sh. Logs into $OUT/s17d.tar.xz, the printout into $OUT/stdout.txt.
#   run(command="CAP=560 bash benches/gpu/s17d.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
BACK="${OUT:-/tmp/s17d_back}"
mkdir -p "$BACK"
export OUT=/tmp/s17d_work
exec > >(tee "$BACK/stdout.txt") 2>&1
trap 'tar cJf "$BACK/s17d.tar.xz" -C "$OUT" . 2>/dev/null; echo "packed $(du -h "$BACK/s17d.tar.xz" | cut -f1)"' EXIT
gpu_setup s17d
gpu_tests_core
gpu_clock_start
sweep() {  # LABEL BIN
  gpu_mark "sweep $1"
  timeout 110 "$2/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 > "$OUT/sweep_$1.log" 2>&1
  rcs="$rcs sweep_$1=$?"
  echo "---- dense + sweep, $1 binaries, at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete|vc|vp)" "$OUT/sweep_$1.log"
}
sweep new "$BIN"
[ -d "$BIN/old" ] && sweep old "$BIN/old"
# The flash kernels' SASS, one file per function (the whole cache's disassembly stays on the machine).
sass_all=/tmp/s17d_sass
bash "$here/sass_hist.sh" "$CLEANGATE_KERNEL_CACHE" "$sass_all" attention_flash_k2w6_bf16_d128 \
  attention_flash_k2_bf16_d128 attention_flash_w8_bf16_d128 attention_flash_w8_bf16_d64 attention_flash_bf16_d80 \
  2>&1 | grep -E "^----|^  loop" | cut -c1-220
mkdir -p "$OUT/sass"
python3 - "$sass_all" "$OUT/sass" <<'PY'
import os, re, sys
src, dst = sys.argv[1], sys.argv[2]
want = {"attention_flash_k2w6_bf16_d128", "attention_flash_k2_bf16_d128", "attention_flash_w8_bf16_d128",
        "attention_flash_w8_bf16_d64", "attention_flash_bf16_d80"}
for f in sorted(os.listdir(src)):
    if not f.endswith(".sass"):
        continue
    cur, lines = None, []
    def flush():
        if cur in want and lines:
            open(os.path.join(dst, cur + ".sass"), "w").write("".join(lines))
    for line in open(os.path.join(src, f)):
        m = re.match(r"\s*Function : (\S+)", line)
        if m:
            flush()
            cur, lines = m.group(1), []
        if cur in want and line.strip():
            lines.append(line)
    flush()
print("sass files:", sorted(os.listdir(dst)))
PY
if [ "$(cap_left)" -gt 70 ]; then
  # flash_split's key-group test: per case a one-group launch (Some(false)), then the key-group one. The first
  # four matches are case 0 (375 rows: w8, k2w6) and case 1 (375 + 230 base: w8, k2w6). Full set, the report kept
  # (with the source page: stall samples per SASS instruction), the clocks left alone (METHOD.md).
  NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
  ncu_limit=$(( $(cap_left) - 10 )); [ "$ncu_limit" -gt 90 ] && ncu_limit=90
  CLEANGATE_CUDA_TESTS=1 timeout "$ncu_limit" "$NCU" -k "regex:attention_flash_(k2w6|w8)_bf16_d128" -c 4 \
    --set full --clock-control none -o "$OUT/ncu_flash" -f \
    "$BIN/kernels_tests" --test-threads 1 key_groups_match_one_group > "$OUT/ncu_run.txt" 2>&1
  echo "---- ncu (rc $?) at $(el) s"; tail -4 "$OUT/ncu_run.txt"
  "$NCU" --import "$OUT/ncu_flash.ncu-rep" --page details > "$OUT/ncu_details.txt" 2>&1
  grep -E "^  [a-z_]+|Duration|Issue Slots Busy|Issued Ipc|Eligible Warps|Active Warps Per|Warp Cycles Per Issued|No Eligible|Registers Per|Achieved Occupancy|Theoretical Occupancy|L2 Hit|Mem Busy|Executed Instructions  " \
    "$OUT/ncu_details.txt" | sed -E 's/ {2,}/  /g' | head -80
  "$NCU" --import "$OUT/ncu_flash.ncu-rep" --page source --print-source sass --csv > "$OUT/ncu_source.csv" 2> "$OUT/ncu_source.err"
  echo "source page rc $? ($(wc -l < "$OUT/ncu_source.csv") lines)"; head -c 300 "$OUT/ncu_source.err"
fi
if [ "$(cap_left)" -gt 340 ]; then
  CHUNKS=150 gpu_rollout_arms
else
  echo "---- rollout skipped: $(cap_left) s left"
fi
gpu_clock_summary
if [ "$(cap_left)" -gt 150 ]; then
  timeout $(( $(cap_left) - 5 )) "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 --tune-vision 3 > "$OUT/serve_tune.log" 2>&1
  rcs="$rcs serve_tune=$?"
  grep -E "^  (vision|llm|head|serve) |tuning in the graph|^    (SigLIP|DINOv2)|^  (arm|heuristic|tuned)|Error|error" "$OUT/serve_tune.log"
fi
echo "rc:$rcs total $(el) s"
