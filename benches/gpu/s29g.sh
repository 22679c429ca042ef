#!/usr/bin/env bash
# Session 29 (H100): the pipelined wgmma flash configurations g4p / g8p (FL_PIPE with WG: the next tile's S in
# flight through this tile's softmax; emulator-checked, bitwise equal to the exported kernel there) against v1, g4,
# g8 and the launcher's default, on cuda_check's OFT shapes (equality to v1 within 5e-3 for wgmma, median of 50
# launches); then, with time left, the sweep's LLM stage with CLEANGATE_FLASH=g8p against the default.
#   run(command="CAP=230 bash benches/gpu/s29g.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29g
gpu_setup s29g
FLASH_TIMEOUT=150 gpu_flash_table "v1|v8|g4|g4b|g8|g4p|g8p|default"
grep -E "OPTIONAL FAMILY FAILED|differ" "$OUT/flash_variants.log" | head -8
ARMS=(--arm "delete primary r=0.9" --arm "reuse primary r=0.9")
for v in g8p default; do
  [ "$(cap_left)" -gt 35 ] || break
  CLEANGATE_VISION_TUNE=0 CLEANGATE_FLASH=$v SWEEP_TIMEOUT=40 gpu_sweep "$v" "$BIN" "${ARMS[@]}" > /dev/null
  echo "$v: $(grep -E "^  (llm|reuse|delete) " "$OUT/sweep_$v.log" | awk '{printf "%s %s  ", $1, ($1=="llm" ? $3 : $(NF-2))}')"
done
echo "rc:$rcs total $(el) s"
