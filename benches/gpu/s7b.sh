#!/usr/bin/env bash
# Session 7, second call: the CUDA tests of the new binaries (lean tile loader LEAN = 2 and the FFMA softmax in
# every exported flash kernel, the 8-wide rmsnorm, the vision branches at two node priorities); the flash
# table (v8 = the first lean loader, v4 = no lean loader, default = LEAN 2, in one process) and the SASS opcode
# histogram of the new kernel; the dense serve three ways in one call — new binaries, new binaries with
# CLEANGATE_VISION_PRIORITY=off, and the previous commit's binaries (.gpubin/old.tar.xz: the kernel changes
# without the vision priorities) — then PyTorch, then the dense serve + sparse sweep; with time left under CAP,
# the per-kernel profile of one dense serve.
#   run(command="CAP=560 bash benches/gpu/s7b.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s7b
gpu_tests
echo "tests done at $(el) s"
export CLEANGATE_KERNEL_CACHE=/tmp/s7b_kcache
mkdir -p "$CLEANGATE_KERNEL_CACHE"
# v4: no lean loader; v8: LEAN 1; default: LEAN 2 + FFMA
gpu_flash_table "v4|v8|default"
bash "$here/sass_hist.sh" "$CLEANGATE_KERNEL_CACHE" /tmp/s7b_sass attention_flash_w5_bf16_d128 attention_flash_v8_bf16_d128
f=$(grep -l "Function : attention_flash_w5_bf16_d128" /tmp/s7b_sass/*.sass 2>/dev/null | head -1)
[ -n "$f" ] && python3 - "$f" "$OUT/flash_w5_d128.sass" <<'PY'
import sys
# Only the 605-row kernel's function (the whole family's listing is too large to bring back).
out, keep = [], False
for line in open(sys.argv[1]):
    if "Function :" in line:
        keep = "attention_flash_w5_bf16_d128" in line
    if keep:
        out.append(line.split("/* 0x")[0].rstrip() + "\n")
open(sys.argv[2], "w").writelines(out)
PY
gpu_dense new "$BIN"
gpu_dense new_prio_off "$BIN" CLEANGATE_VISION_PRIORITY=off
[ -d "$BIN/old" ] && gpu_dense old "$BIN/old"
gpu_dense new_again "$BIN"
gpu_torch
t=$(( ${CAP:-560} - 10 - $(el) )); [ "$t" -lt 30 ] && t=30
timeout "$t" "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/serve_sweep.log" 2>&1
echo "---- new binaries, dense + sweep (rc $?) at $(el) s"
grep -vE "loading .*%|^oft|L = |host prep|total |GEMM tuning|^    +[0-9]+ ×" "$OUT/serve_sweep.log" | tail -26
echo "measurements done at $(el) s"
gpu_profile "${CAP:-560}"
echo "rc:$rcs total $(el) s"
