#!/usr/bin/env bash
# Session 15, for an H100 (the issues' card): `vit_gemms --tune` (the forked ViT GEMM chains with cuBLASLt's
# algorithms picked by timing the whole captured graph, ≈ 30 s), the core CUDA tests, issue 6's sweep (dense +
# reuse / delete × r × views + the two refresh presets, 20 runs, 20 ms apart), then issue 7's five arms in rollout
# with as many serves per arm as the time left allows (CHUNKS, default 150). The side-stream candidate rows are on
# (the default since 9d862ee; the variable is set too, for older binaries).
# Predicted from the H200 (session 15) and session 10's H100 dense (15.45 ms): every row within ±0.3 ms of the H200.
# The in-graph tuning (vit_gemms --tune on the GEMM chains alone, then oft_serve_gpu --tune-vision 3 in the real
# embedding graph, heuristic / tuned alternating): if the tuned picks take ≥ 0.1 ms off the vision stage, running
# that search at the service's warm-up is the next change; session 9's per-GEMM tuning found nothing there.
#   run(command="CAP=360 bash benches/gpu/s15b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s15b
export CLEANGATE_PRUNER_SIDE_ROWS=1
timeout 90 "$BIN/vit_gemms" --tune > "$OUT/vit_gemms.log" 2>&1
rcs="$rcs vit_gemms=$?"
grep -E "^  (serial|forked|padded|tuned)|In-graph|^  pass|alternating|^    [0-9]" "$OUT/vit_gemms.log"
gpu_tests_core
# The same search in the real embedding graph (OftPolicy::tune_vision_gemms), then heuristic / tuned alternating.
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 20 --tune-vision 3 > "$OUT/serve_tune.log" 2>&1
rcs="$rcs serve_tune=$?"
grep -E "^  (vision|llm|head|serve) |tuning in the graph|^    (SigLIP|DINOv2)|^  (arm|heuristic|tuned)|Error|error" "$OUT/serve_tune.log"
gpu_clock_start
gpu_mark sweep
timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- dense + sweep, --gap-ms 20 at $(el) s"
grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete|vc|vp)" "$OUT/sweep.log"
CHUNKS=${CHUNKS:-150} gpu_rollout_arms
gpu_clock_summary
echo "rc:$rcs total $(el) s"
