#!/usr/bin/env bash
# Session 29 (H100): the decoder's flash launch configurations inside the graph. s29b: attention is 0.69 ms of
# delete primary's 8.40 ms decoder stage and 1.15 of reuse primary's 8.85; the launcher (`flash_kernel_for`, key
# groups since session 16) was chosen from H200 whole-serve runs and alone timings. One process per switch (each is
# read once), the baseline first and last; the LLM stage p50 of the dense serve and four sparse arms.
#   run(command="CAP=300 bash benches/gpu/s29f.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29f
gpu_setup s29f
export CLEANGATE_VISION_TUNE=0
ARMS=(--arm "delete primary r=0.9" --arm "reuse primary r=0.9" --arm "delete all r=0.9" --arm "reuse all r=0.9")
for v in base CLEANGATE_FLASH_GROUPS=0 CLEANGATE_FLASH_SPLITS=2 CLEANGATE_FLASH_SPLITS=3 CLEANGATE_FLASH=v3 \
         CLEANGATE_FLASH=v8 CLEANGATE_FLASH=v1 base2; do
  [ "$(cap_left)" -gt 30 ] || break
  label=${v//=/_}
  case $v in base*) set -- ;; *) set -- "$v" ;; esac
  env "$@" timeout 45 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 "${ARMS[@]}" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs $label=$?"
  llm=$(grep -E "^  llm " "$OUT/sweep_$label.log" | awk '{print $3}')
  rows=$(grep -E "^  (delete|reuse) " "$OUT/sweep_$label.log" | awk '{printf "%s %s=%s  ", $1, $2, $(NF-2)}')
  echo "$v: dense llm $llm | $rows"
done
echo "rc:$rcs total $(el) s"
