#!/usr/bin/env bash
# Session 29 (H100): what each kind of decoder launch costs inside the captured graph. CLEANGATE_DECODER_ABLATE
# (model/gpu_llm_ablate.rs; a timing experiment, the outputs are wrong) leaves the named launches out of the
# unprobed decoder graphs; one process per variant (the switch is read once), the dense serve and three sparse
# arms each, the baseline first and last. The LLM stage's drop against the baseline is the launches' in-graph cost.
#   run(command="CAP=330 bash benches/gpu/s29b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29b
gpu_setup s29b
export CLEANGATE_VISION_TUNE=0  # the vision stage is not what this measures: 3 s a process saved
ARMS=(--arm "delete primary r=0.9" --arm "reuse primary r=0.9" --arm "delete all r=0.9")
for v in none flash rope norm swiglu rope,norm,swiglu qkv o gate_up down none; do
  [ "$(cap_left)" -gt 30 ] || break
  label=${v//,/+}
  CLEANGATE_DECODER_ABLATE=$([ "$v" = none ] && echo 0 || echo "$v") SWEEP_TIMEOUT=40 gpu_sweep "$label" "$BIN" "${ARMS[@]}" > /dev/null
  llm=$(grep -E "^  llm " "$OUT/sweep_$label.log" | awk '{print $3}')
  rows=$(grep -E "^  (delete|reuse) " "$OUT/sweep_$label.log" | awk '{print $(NF-2)}' | tr '\n' ' ')
  echo "ablate $v: dense llm $llm | delete primary, reuse primary, delete all llm: $rows"
done
echo "rc:$rcs total $(el) s"
