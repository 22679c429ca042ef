#!/usr/bin/env bash
# Session 12: where vp+refresh's extra LLM-stage time goes (the H200 rollout had vp+refresh's LLM stage 9.49 ms
# against vc+refresh's 9.26, where delete at r = 0.9 from layer 3 should be ≈ 0.6 ms cheaper than reuse from
# layer 2). The sweep's rows with the gate's host time (`gate`): the attention gate at layer 0 and 3, the two
# presets (their VLA-Pruner prior filled, so the diversity filter runs), reuse primary; default branch priority
# (side since this session). Predicted: the vp+refresh row's LLM stage exceeds "delete primary r=0.9 p=3" by
# about its gate time (the GPU idles while the host waits for the candidates' rows and filters them).
#   run(command="CAP=120 bash benches/gpu/s12c.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s12c
timeout $(( $(cap_left) - 5 )) "$BIN/oft_serve_gpu" --runs 30 --warmup 3 --sweep --gap-ms 20 \
  --arm "delete primary r=0.9" --arm "delete primary r=0.9 p=3" --arm "vp+refresh r=0.9" \
  --arm "vc+refresh r=0.9" --arm "reuse primary r=0.9" --arm "delete all r=0.9" > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
grep -E "^  (vision|llm|head|serve) |^  (sparse|arm|dense|reuse|delete|vp|vc)" "$OUT/sweep.log"
echo "rc:$rcs total $(el) s"
