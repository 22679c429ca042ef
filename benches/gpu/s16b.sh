#!/usr/bin/env bash
# Session 16, on the machine s16a.sh left warm: the ViTs' attention with and without key groups (4 dense serves,
# ≈ 80 s), the in-graph ViT GEMM algorithm choice (oft_serve_gpu
# --tune-vision 3: OftPolicy::tune_vision_gemms' coordinate descent in the real embedding graph, then heuristic /
# tuned alternating, 3 rounds), then issue 7's five arms in rollout in the time left (W = 400 ms, 300 serves per
# arm over two controllers, episodes of 50). CLEANGATE_FLASH_GROUPS as the caller sets it (s16a's verdict).
# Predicted: tuned picks −0.05 to −0.15 ms of the vision stage (session 9's per-GEMM tuning found nothing; this
# one times the whole graph, where the two chains share the SMs).
#   run(command="CLEANGATE_FLASH_GROUPS=1 CAP=540 bash benches/gpu/s16b.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s16b
echo "CLEANGATE_FLASH_GROUPS=${CLEANGATE_FLASH_GROUPS:-unset}"
# The ViTs with and without the key-group kernels (CLEANGATE_VISION_GROUPS; dense serve, alternating processes,
# two rounds): session 16's one-process-each A/B put them 0.06 ms slower, within twice its process spread.
for round in 1 2; do
  for vg in 0 1; do gpu_dense "vision_groups${vg}_r$round" "$BIN" CLEANGATE_VISION_GROUPS=$vg; done
done
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 --tune-vision 3 > "$OUT/serve_tune.log" 2>&1
rcs="$rcs serve_tune=$?"
grep -E "^  (vision|llm|head|serve) |tuning in the graph|^    (SigLIP|DINOv2)|^  (arm|heuristic|tuned)|Error|error" "$OUT/serve_tune.log"
gpu_clock_start
if [ "$(cap_left)" -gt 330 ]; then
  CHUNKS=${CHUNKS:-150} gpu_rollout_arms
else
  echo "---- rollout skipped: $(cap_left) s left (it needs 330)"
fi
gpu_clock_summary
echo "rc:$rcs total $(el) s"
