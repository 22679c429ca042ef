#!/usr/bin/env bash
# Session 3 lease: the CUDA tests on the new binaries (.gpubin/bins.tar.xz), then the dense serve of the old
# binaries (.gpubin/old.tar.xz, the commit before the change) against the new ones (heuristic GEMMs, and with
# CLEANGATE_GEMM_TUNE=1: L2-flushed tuning) in one lease, then the per-kernel profile of one new dense serve
# and a short rollout (stage timings per session).
#   run(command="bash benches/gpu/s3b.sh", carry=[".gpubin"])
set -uo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-/tmp/s3b_out}"
mkdir -p "$OUT"
BIN=.gpubin
[ -f "$BIN/bins.tar.xz" ] && tar xJf "$BIN/bins.tar.xz" -C "$BIN"
if [ -f "$BIN/old.tar.xz" ]; then mkdir -p "$BIN/old" && tar xJf "$BIN/old.tar.xz" -C "$BIN/old"; fi
export CLEANGATE_FIXTURES="$PWD/tests/fixtures"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader
rcs=""
t0=$(date +%s)
CLEANGATE_CUDA_TESTS=1 timeout 120 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
for t in cuda_graphs skip_mechanisms refresh_engine; do
  CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/${t}_tests" --test-threads 1 > "$OUT/$t.log" 2>&1
  rcs="$rcs $t=$?"
done
grep -hE "^test result|FAILED|panicked at" "$OUT"/*_tests.log "$OUT"/cuda_graphs.log "$OUT"/skip_mechanisms.log \
  "$OUT"/refresh_engine.log | head -20
echo "tests took $(( $(date +%s) - t0 )) s"
serve() { # label, binary dir, extra env
  local label=$1 dir=$2; shift 2
  env "$@" timeout 100 "$dir/oft_serve_gpu" --runs "${RUNS:-30}" --warmup 3 > "$OUT/serve_$label.log" 2>&1
  echo "---- $label (rc $?)"; grep -vE "loading .*%" "$OUT/serve_$label.log" | head -14
}
[ -d "$BIN/old" ] && serve old "$BIN/old"
serve new "$BIN"
serve new_tuned "$BIN" CLEANGATE_GEMM_TUNE=1
echo "serves done at $(( $(date +%s) - t0 )) s"
echo "==== profile"
OUT="$OUT" PROFILE_TIMEOUT="${PROFILE_TIMEOUT:-150}" bash benches/gpu/profile.sh
echo "profile done at $(( $(date +%s) - t0 )) s"
echo "==== rollout_gpu (short)"
timeout "${ROLLOUT_TIMEOUT:-170}" "$BIN/rollout_gpu" --chunks "${CHUNKS:-100}" --window-ms 400 --episode 50 \
  > "$OUT/rollout.log" 2>&1
rcs="$rcs rollout=$?"
grep -v "loading" "$OUT/rollout.log"
echo "rc:$rcs total $(( $(date +%s) - t0 )) s"
