#!/usr/bin/env bash
# Session 4, first lease (one call): the CUDA tests on the new binaries (.gpubin/bins.tar.xz: pipelined flash
# fragments, the centre crop on the GPU), the flash configurations' bitwise check and timings with registers
# and occupancy (cuda_check --flash-variants), then dense serves in this order: the old binaries
# (.gpubin/old.tar.xz, session 3's measured 92d88da), the new default, the new binaries with each flash
# configuration (CLEANGATE_FLASH=v0…v3), and the new default's sparse sweep.
#   run(command="bash benches/gpu/s4a.sh", carry=[".gpubin"])
set -uo pipefail
source "$(dirname "$0")/common.sh"
gpu_setup s4a
t0=$(date +%s)
gpu_tests
echo "tests done at $(( $(date +%s) - t0 )) s"
timeout 120 "$BIN/cuda_check" --flash-variants > "$OUT/flash_variants.log" 2>&1
rcs="$rcs variants=$?"
grep -E "^flash|differ|error" "$OUT/flash_variants.log" | head -40
echo "variants done at $(( $(date +%s) - t0 )) s"
dense() {  # dense LABEL BINARY [ENV...]
  local label=$1 bin=$2
  shift 2
  env "$@" timeout 90 "$bin" --runs "${RUNS:-20}" --warmup 3 > "$OUT/serve_$label.log" 2>&1
  echo "---- $label (rc $?)"
  grep -E "vision|llm|head|serve|TFLOP|total" "$OUT/serve_$label.log" | grep -v loading | head -8
}
[ -d "$BIN/old" ] && dense old "$BIN/old/oft_serve_gpu"
dense new "$BIN/oft_serve_gpu"
for v in ${VARIANTS:-v0 v3 v2}; do
  dense "new_$v" "$BIN/oft_serve_gpu" CLEANGATE_FLASH=$v
done
echo "dense done at $(( $(date +%s) - t0 )) s"
timeout 150 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/sweep.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- new default, dense + sweep"; grep -vE "loading .*%" "$OUT/sweep.log" | tail -22
echo "rc:$rcs total $(( $(date +%s) - t0 )) s"
# Per-kernel GPU time of one dense serve (new default), in what is left of the call's 600 s.
left=$(( 560 - ($(date +%s) - t0) ))
if [ "$left" -gt 90 ]; then
  PROFILE_TIMEOUT=$left OUT="$OUT/profile" bash benches/gpu/profile.sh 2>&1 | tail -45
fi
echo "end at $(( $(date +%s) - t0 )) s"
