#!/usr/bin/env bash
# Session 21's fourth call (H100): the dense serve at 20 and 200 ms spacing, alternated twice, the clocks logged.
# Why: in s21a the rollout's vision stage (one serve every 200 ms) was 2.89–2.98 ms against the sweep's 2.71 (20 ms
# apart), the LLM stage the same. Logs in $OUT (serve_gap20.log / serve_gap200.log: the last round of each).
#   run(command="bash benches/gpu/s21c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s21c
gpu_clock_start
for r in 1 2; do
  for g in 20 200; do
    gpu_dense_gap "$g" 60
  done
done
gpu_clock_summary
