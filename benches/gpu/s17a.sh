#!/usr/bin/env bash
# Session 17, first call (the H100 is the issues' card; the binaries of 194e343, the current default: key groups for
# the decoder, one group for the ViTs):
#   1. core CUDA tests (kernels, parity, cuda_graphs: they also compile every kernel into this run's NVRTC cache);
#   2. issue 6's sweep with the defaults (one process, 20 runs 20 ms apart);
#   3. the SASS of the flash kernels the serve launches (decoder: k2w6 / k2 / w8 at d 128; ViTs: w8 d 64, the
#      4-warp d 80), one text file each into $OUT/sass/: what the main loop spends its ≈ 1450 instructions a key
#      tile on, read off line by line on the CPU machine (session 9 counted opcodes only);
#   4. issue 7's five arms in rollout (W = 400 ms, 150 chunks per controller, two controllers: 300 serves an arm),
#      if 330 s are left;
#   5. Nsight Compute (full set, the clocks left alone) on the decoder's flash launches in flash_split's key-group
#      test: 375 rows and 375 + 230 base columns, each with the one-group w8 kernel and the key-group k2w6 one
#      (duration, issue slots, stall reasons, and per SASS instruction the stall samples), if 70 s are left;
#   6. the skip_mechanisms and refresh_engine CUDA tests in the time left.
# CAP=570 fits 1–5 (≈ 40 + 55 + 10 + 330 + 60 s).
# At most 8 files come back from a call's $OUT: the logs, SASS and ncu files are written to a work folder and
# packed into $OUT/s17a.tar.xz when the script exits; $OUT/stdout.txt is the whole printout.
#   run(command="CAP=570 bash benches/gpu/s17a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
BACK="${OUT:-/tmp/s17a_back}"
mkdir -p "$BACK"
export OUT=/tmp/s17a_work
exec > >(tee "$BACK/stdout.txt") 2>&1
trap 'tar cJf "$BACK/s17a.tar.xz" -C "$OUT" . 2>/dev/null; echo "packed $(du -h "$BACK/s17a.tar.xz" | cut -f1)"' EXIT
gpu_setup s17a
gpu_tests_core
gpu_clock_start
gpu_mark sweep
timeout 110 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- dense + sweep (defaults) at $(el) s"
grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete|vc|vp)" "$OUT/sweep.log"
# The flash kernels' SASS, one file per function (the whole cache's disassembly stays on the machine).
sass_all=/tmp/s17a_sass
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
if [ "$(cap_left)" -gt 330 ]; then
  CHUNKS=150 gpu_rollout_arms
else
  echo "---- rollout skipped: $(cap_left) s left"
fi
gpu_clock_summary
if [ "$(cap_left)" -gt 70 ]; then
  # flash_split's key-group test: per case a one-group launch (Some(false)), then the key-group one. The first
  # four matches are case 0 (375 rows: w8, k2w6) and case 1 (375 + 230 base: w8, k2w6). Full set, the report kept
  # (with the source page: stall samples per SASS instruction), the clocks left alone (METHOD.md).
  NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
  CLEANGATE_CUDA_TESTS=1 timeout $(( $(cap_left) - 10 )) "$NCU" -k "regex:attention_flash_(k2w6|w8)_bf16_d128" -c 4 \
    --set full --clock-control none -o "$OUT/ncu_flash" -f \
    "$BIN/kernels_tests" --test-threads 1 key_groups_match_one_group > "$OUT/ncu_run.txt" 2>&1
  echo "---- ncu (rc $?) at $(el) s"; tail -4 "$OUT/ncu_run.txt"
  "$NCU" --import "$OUT/ncu_flash.ncu-rep" --page details > "$OUT/ncu_details.txt" 2>&1
  grep -E "^  [a-z_]+|Duration|Issue Slots Busy|Issued Ipc|Eligible Warps|Active Warps Per|Warp Cycles Per Issued|No Eligible|Registers Per|Achieved Occupancy|Theoretical Occupancy|L2 Hit|Mem Busy|Executed Instructions  " \
    "$OUT/ncu_details.txt" | sed -E 's/ {2,}/  /g' | head -80
  "$NCU" --import "$OUT/ncu_flash.ncu-rep" --page source --print-source sass --csv > "$OUT/ncu_source.csv" 2> "$OUT/ncu_source.err"
  echo "source page rc $? ($(wc -l < "$OUT/ncu_source.csv") lines)"; head -c 300 "$OUT/ncu_source.err"
fi
if [ "$(cap_left)" -gt 60 ]; then
  gpu_tests_sparse
fi
echo "rc:$rcs total $(el) s"
