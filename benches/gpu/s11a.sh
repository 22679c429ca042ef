#!/usr/bin/env bash
# Written at the end of session 10 for the next session: the CUDA tests that did not run on d5c2eb1's binaries
# (skip_mechanisms, refresh_engine), then the sparse sweep (issue 6's table: reuse / delete, r ∈ {0.5, 0.7,
# 0.9, 0.97}, primary and both views) in the same process as a dense serve, serves 20 ms apart, then the
# PyTorch baseline at the same spacing. ≈ 150 s with the 15 s load. Then s10a.sh for issue 7's five arms.
#   run(command="CAP=200 bash benches/gpu/s11a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s11a
gpu_clock_start
gpu_tests_sparse
gpu_mark sweep
timeout $(( $(cap_left) - 50 )) "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 > "$OUT/sweep_gap20.log" 2>&1
rcs="$rcs sweep=$?"
echo "---- dense + sweep, --gap-ms 20 at $(el) s"; grep -vE "loading|^ +[0-9]+ ×" "$OUT/sweep_gap20.log" | tail -40
left=$(cap_left); [ "$left" -gt 45 ] && gpu_torch_gap 20 $(( left - 5 > 100 ? 100 : left - 5 ))
gpu_clock_summary
echo "rc:$rcs total $(el) s"
