#!/usr/bin/env bash
# Session 11, after s11b.sh: issue 6's sparse sweep (reuse / delete, r ∈ {0.5, 0.7, 0.9, 0.97}, primary and
# both views, in the process of a dense serve), serves 20 ms apart, with the environment the call passes
# (CLEANGATE_BRANCH_PRIORITY as s11b chose); with SPLITS=N set, a second sweep with CLEANGATE_FLASH_SPLITS=N
# (every decoder flash launch split N ways); with TUNE=1, a third with CLEANGATE_GEMM_TUNE=1 over the four
# r = 0.9 arms (cuBLASLt's top candidates timed per GEMM shape, the fastest used: heuristic against best per
# sparse shape, M = 145 / 375 rows, and what the tuned picks do end to end); then the PyTorch baseline at the
# same spacing. The sweep prints vision / LLM / head p50 per arm (where a sparse row's time goes).
#   run(command="CAP=220 CLEANGATE_BRANCH_PRIORITY=side SPLITS=2 bash benches/gpu/s11c.sh", carry=[".gpubin"],
#       kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s11c
echo "CLEANGATE_BRANCH_PRIORITY=${CLEANGATE_BRANCH_PRIORITY:-equal} SPLITS=${SPLITS:-none}"
gpu_clock_start
# sweep LABEL [VAR=VALUE...] [-- oft_serve_gpu args...]
sweep() {
  local label=$1 envs=() args=()
  shift
  while [ $# -gt 0 ] && [ "$1" != -- ]; do envs+=("$1"); shift; done
  [ "${1:-}" = -- ] && shift
  args=("$@")
  gpu_mark "sweep_$label"
  env "${envs[@]}" timeout $(( $(cap_left) - 40 )) "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 \
    "${args[@]}" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs sweep_$label=$?"
  echo "---- dense + sweep, $label, --gap-ms 20 at $(el) s"
  grep -E "^  (vision|llm|head|serve) |^  (arm|dense|reuse|delete) |^ +[0-9]+ × |sum over" "$OUT/sweep_$label.log"
}
sweep default
[ -n "${SPLITS:-}" ] && [ "$(cap_left)" -gt 90 ] && sweep "splits$SPLITS" CLEANGATE_FLASH_SPLITS="$SPLITS"
[ "${TUNE:-}" = 1 ] && [ "$(cap_left)" -gt 90 ] && sweep tuned CLEANGATE_GEMM_TUNE=1 -- \
  --arm "reuse primary r=0.9" --arm "delete primary r=0.9" --arm "reuse all r=0.9" --arm "delete all r=0.9"
left=$(cap_left); [ "$left" -gt 45 ] && gpu_torch_gap 20 $(( left - 5 > 100 ? 100 : left - 5 ))
gpu_clock_summary
echo "rc:$rcs total $(el) s"
