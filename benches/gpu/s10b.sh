#!/usr/bin/env bash
# Session 10: the row kernels with every cached chunk's load in flight at once (RMSNorm 4 chunks of x and w
# in registers, residual_layernorm's w and b loaded with x, RoPE 2 tasks a thread in 256-thread blocks,
# swiglu's 32-bit division; and the weight loader's fewer host passes) against the binaries before them
# (old.tar.xz = 51ccbeb).
# 1. The CUDA tests those kernels touch (kernels unit tests, parity CUDA, cuda_graphs).
# 2. Dense serve new / old / new / old, each its own process, --gap-ms 20 (the SM clock does not sag).
# 3. PyTorch CUDA-graph baseline at the same spacing.
# Predicted: LLM −0.15 to −0.3 ms (RMSNorm 65 launches ≈ −2 to −3 µs each, RoPE 32 × ≈ −3 µs), vision
# −0.03 to −0.08 (98 LayerNorms, throughput-shared by the two backbones).
#   run(command="CAP=270 bash benches/gpu/s10b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s10b
gpu_tests_core
gpu_clock_start
for run in new_1:$BIN old_1:$BIN/old new_2:$BIN old_2:$BIN/old; do
  label=${run%%:*} bin=${run#*:}
  [ "$(cap_left)" -gt 45 ] || break
  gpu_mark "dense_$label"
  timeout 80 "$bin/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 > "$OUT/serve_$label.log" 2>&1
  echo "---- dense, $label, --gap-ms 20 (rc $?) at $(el) s, $(grep -oE "load [0-9.]+ s" "$OUT/serve_$label.log")"
  grep -E "^  (vision|llm|head|serve) " "$OUT/serve_$label.log"
done
left=$(cap_left); [ "$left" -gt 45 ] && gpu_torch_gap 20 $(( left - 5 > 100 ? 100 : left - 5 ))
gpu_clock_summary
echo "rc:$rcs total $(el) s"
