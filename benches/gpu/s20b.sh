#!/usr/bin/env bash
# Session 20's second call (H100): programmatic dependent launch per stage. s20a's one A/B (CLEANGATE_PDL=1 against
# unset, one sweep each) put the vision stage at −0.12 to −0.17 ms and the sparse decoder at up to +0.1 ms, so
# `CLEANGATE_PDL` now takes a list of stages. Here: issue 6's sweep with PDL off, on for vision only, on for
# vision and head, and on everywhere, in two alternated rounds in one call (8 processes, the same binaries), then
# the dense serve with CLEANGATE_BRANCH_PRIORITY=main and =equal against the default side (only measured on an
# H200 so far: side −0.05 ms of vision). Predicted: vision-only PDL −0.1 to −0.15 ms serve p50 on every row.
# This commit makes the KV-base prestage the default (s20a), so the sweep's refresh rows use it.
# Logs packed in $OUT/s20b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=420 bash benches/gpu/s20b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s20b
gpu_setup s20b
gpu_tests_core
gpu_clock_start
for round in 1 2; do
  for p in none vision vision,head all; do
    [ "$(cap_left)" -gt 45 ] || break 2
    case $p in none) v=0 ;; all) v=1 ;; *) v=$p ;; esac
    CLEANGATE_PDL=$v gpu_sweep "pdl_${p/,/_}_$round" "$BIN" > /dev/null
    echo "sweep PDL=$v round $round done at $(el) s"
  done
done
# The rows that carry the targets, per process: serve p50 / vision / LLM (ms).
python3 - "$OUT" <<'PY'
import glob, os, re, sys
want = ["dense", "vc+refresh r=0.9", "vp+refresh r=0.9", "delete primary r=0.9", "reuse primary r=0.9",
        "delete all r=0.9", "reuse all r=0.9"]
print("%-22s" % "serve p50 / vision / llm" + "".join("%24s" % w[:22] for w in want))
for f in sorted(glob.glob(os.path.join(sys.argv[1], "sweep_pdl_*.log")), key=lambda f: (f[-5], f)):
    rows = {}
    for line in open(f):
        m = re.match(r"^  (\S.*?\S)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)", line)
        if m:
            rows[m.group(1)] = (float(m.group(3)), float(m.group(6)), float(m.group(7)))
    name = os.path.basename(f)[len("sweep_"):-4]
    print("%-22s" % name + "".join("%24s" % ("%.2f / %.2f / %.2f" % rows[w] if w in rows else "-") for w in want))
PY
for bp in main equal side; do
  [ "$(cap_left)" -gt 30 ] || break
  gpu_mark "priority $bp"
  gpu_dense "priority_$bp" "$BIN" CLEANGATE_BRANCH_PRIORITY=$bp
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
