#!/usr/bin/env bash
# Written at the end of session 9 for the next session's first call: the cp.async position load in the lean
# tile loaders (every flash kernel; v8s keeps the old plain load), against session 9's binaries.
# Carry both archives: .gpubin/bins.tar.xz (this commit) and .gpubin/old.tar.xz (20fd71c, the binaries of
# s9b–s9f: same code but the synchronous position load).
# 1. The CUDA tests a kernel change touches (kernels unit tests, parity CUDA cases, cuda_graphs).
# 2. The flash table: v8 vs v8s (the change alone, same process), p8 / p4 (the pipelined key loop, FL_PIPE:
#    S of tile j + 1 issued before tile j's softmax), the wgmma g4b, the exported choice. If p8 or p4 beats
#    v8 at 605 rows, the next step is an exported pipelined configuration and a dense serve with it
#    (CLEANGATE_FLASH=p8 runs it everywhere for a first look).
# 3. Dense serve, new / old / new / old, each its own process, at --gap-ms 20 (serves spaced so that the SM
#    clock does not sag: RESULTS, session 9), then the PyTorch baseline at the same spacing.
# 4. With time left: the skip_mechanisms and refresh_engine CUDA tests.
#   run(command="CAP=420 bash benches/gpu/s9g.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s9g
gpu_tests_core
[ "$(cap_left)" -gt 60 ] && CLEANGATE_WGMMA=1 gpu_flash_table "v8|v8s|p8|p4|g4b|default"
gpu_clock_start
for run in new_1:$BIN old_1:$BIN/old new_2:$BIN old_2:$BIN/old; do
  label=${run%%:*} bin=${run#*:}
  [ "$(cap_left)" -gt 45 ] || break
  [ -x "$bin/oft_serve_gpu" ] || { echo "no $bin/oft_serve_gpu (carry old.tar.xz)"; continue; }
  gpu_mark "dense_$label"
  timeout 80 "$bin/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 > "$OUT/serve_$label.log" 2>&1
  echo "---- dense, $label, --gap-ms 20 (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_$label.log"
done
left=$(cap_left); [ "$left" -gt 60 ] && gpu_torch_gap 20 $(( left - 8 > 100 ? 100 : left - 8 ))
gpu_clock_summary
if [ "$(cap_left)" -gt 70 ]; then
  for t in skip_mechanisms refresh_engine; do
    CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/${t}_tests" --test-threads 1 > "$OUT/${t}_tests.log" 2>&1
    rcs="$rcs $t=$?"
  done
  grep -hE "^test result|FAILED|panicked at" "$OUT"/skip_mechanisms_tests.log "$OUT"/refresh_engine_tests.log | head
fi
echo "rc:$rcs total $(el) s"
