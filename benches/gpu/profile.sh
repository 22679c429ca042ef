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
python3 - "$OUT/ncu.csv" <<'PY'
import csv, sys, collections
rows = [r for r in csv.reader(open(sys.argv[1])) if len(r) > 10]
if not rows:
    print("no ncu rows"); sys.exit(0)
head = rows[0]
ki, vi = head.index("Kernel Name"), head.index("Metric Value")
# One serve = the launches from the last embedding graph's first kernel (the crop + normalise of both
# views) to the end; within it, the vision stage runs up to the LLM's first RMSNorm. (Counting a third of the
# list from the end, as before, cut the eager pass's extra launches into the last "serve".)
body = rows[1:]
names = [r[ki].split("(")[0] for r in body]
starts = [i for i, n in enumerate(names) if n.startswith("crop_normalize2") or n.startswith("normalize2")]
if starts:
    body, names = body[starts[-1]:], names[starts[-1]:]
else:
    print("no embedding-graph start kernel found; using the last third of the launches")
    body = body[2 * len(body) // 3:]
    names = names[2 * len(names) // 3:]
llm_at = next((i for i, n in enumerate(names) if "rmsnorm" in n), len(names))
for label, part in (("vision + projector", body[:llm_at]), ("LLM + head", body[llm_at:])):
    ms = sum(float(r[vi].replace(",", "")) for r in part if r[vi].replace(",", "").replace(".", "").isdigit()) / 1e6
    print(f"{label:<20} {len(part):>5} launches {ms:>8.3f} ms of kernel time (one after another)")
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
print(f"{'total (one serve)':<60} {'':>6} {all_ms:>9.3f}")
PY
