#!/usr/bin/env bash
# GPU machine: per-kernel GPU time of one dense OFT-7B serve through the captured graphs, with Nsight Compute
# (the device image has ncu, no nsys). Each graph node is profiled on its own (--graph-profiling node) for
# one metric only (gpu__time_duration.sum), so the replay cost stays small; clocks and caches are left as
# they are (--clock-control none --cache-control none: the serve's own clocks, weights not flushed from L2
# between kernels, as in a replay). The CSV goes to $OUT; the summary groups kernels by name over the last
# replay only (the launches after the last graph-capture boundary: the last third of the profiled list).
#   run(command="bash benches/gpu/profile.sh", carry=[".gpubin"])
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-/tmp/profile_out}"
mkdir -p "$OUT"
BIN=.gpubin
[ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
# --runs 1 --warmup 1: the warm-up captures; the profiled launches are the replays that follow.
timeout "${PROFILE_TIMEOUT:-500}" "$NCU" --graph-profiling node --metrics gpu__time_duration.sum --clock-control none \
  --cache-control none --csv \
  --print-units base "$BIN/oft_serve_gpu" --runs 1 --warmup 1 > "$OUT/ncu.csv" 2> "$OUT/ncu.log"
echo "ncu rc=$?"
python3 - "$OUT/ncu.csv" <<'PY'
import csv, sys, collections
rows = [r for r in csv.reader(open(sys.argv[1])) if len(r) > 10]
if not rows:
    print("no ncu rows"); sys.exit(0)
head = rows[0]
ki, vi = head.index("Kernel Name"), head.index("Metric Value")
# --warmup 1 runs the eager pass (then captures without launching); --runs 1 replays twice (the staged run
# and the end-to-end run): the same kernels in the same order, so the last third of the list is one replay.
body = rows[1:]
body = body[2 * len(body) // 3:]
tot = collections.defaultdict(lambda: [0, 0.0])
for r in body:
    try:
        t = float(r[vi].replace(",", ""))
    except ValueError:
        continue
    name = r[ki].split("(")[0][:60]
    tot[name][0] += 1
    tot[name][1] += t / 1e6  # ns -> ms
all_ms = sum(v[1] for v in tot.values())
print(f"{'kernel':<60} {'count':>6} {'ms':>9} {'share':>6}")
for name, (n, ms) in sorted(tot.items(), key=lambda kv: -kv[1][1])[:30]:
    print(f"{name:<60} {n:>6} {ms:>9.3f} {100 * ms / all_ms:>5.1f}%")
print(f"{'total (one serve: the last third of the launches)':<60} {'':>6} {all_ms:>9.3f}")
PY
