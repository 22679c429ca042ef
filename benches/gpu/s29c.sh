#!/usr/bin/env bash
# Session 29 (H100): what each kind of ViT-block launch costs inside the embedding graph. CLEANGATE_VISION_ABLATE
# (model/ablate.rs; a timing experiment, the outputs are wrong) leaves the named launches out of every ViT block;
# one process per variant (read once), the dense serve's stage lines, the baseline first and last. s29b did the
# same for the decoder.
#   run(command="CAP=300 bash benches/gpu/s29c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s29c
gpu_setup s29c
export CLEANGATE_VISION_TUNE=0  # the heuristic's picks in every variant (the search would re-rank per variant)
for v in none flash norm qkv proj fc1 fc2 flash,norm qkv,proj,fc1,fc2 none2; do
  [ "$(cap_left)" -gt 25 ] || break
  label=${v//,/+}
  val=$v; case $v in none*) val=0 ;; esac
  CLEANGATE_VISION_ABLATE=$val timeout 40 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_$label.log" 2>&1
  rcs="$rcs $label=$?"
  echo "ablate $v: $(grep -E "^  (vision|llm|serve) " "$OUT/serve_$label.log" | awk '{printf "%s %s  ", $1, $3}')"
done
echo "rc:$rcs total $(el) s"
