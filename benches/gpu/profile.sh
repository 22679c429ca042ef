#!/usr/bin/env bash
# GPU machine: per-kernel GPU time of one dense OFT-7B serve through the captured graphs, with Nsight Compute
# (the device image has ncu, no nsys). Each graph node is profiled on its own (--graph-profiling node) for
# one metric only (gpu__time_duration.sum), so the replay cost stays small; clocks and caches are left as
# they are (--clock-control none --cache-control none: the serve's own clocks, weights not flushed from L2
# between kernels, as in a replay). The CSV goes to $OUT; the summary groups kernels by name over the last
# replay only (the launches after the last graph-capture boundary: the last third of the profiled list).
# PROFILE_ARGS: more oft_serve_gpu arguments; the summary covers the last serve the process ran, so
# PROFILE_ARGS='--sweep --arm "delete primary r=0.9"' profiles one sparse serve (the arm's last).
#   run(command="bash benches/gpu/profile.sh", carry=[".gpubin"])
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-/tmp/profile_out}"
mkdir -p "$OUT"
BIN=.gpubin
[ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
eval "extra=(${PROFILE_ARGS:-})"  # shell words, quotes honoured
# --runs 1 --warmup 1: the warm-up captures; the profiled launches are the replays that follow.
timeout "${PROFILE_TIMEOUT:-500}" "$NCU" --graph-profiling node --metrics gpu__time_duration.sum --clock-control none \
  --cache-control none --csv \
  --print-units base "$BIN/oft_serve_gpu" --runs 1 --warmup 1 "${extra[@]}" > "$OUT/ncu.csv" 2> "$OUT/ncu.log"
echo "ncu rc=$?"
python3 benches/gpu/ncu_serve.py summary "$OUT/ncu.csv"
