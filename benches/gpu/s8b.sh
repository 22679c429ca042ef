#!/usr/bin/env bash
# Session 8, first call: the wgmma flash kernels (attention_flash_hopper.cu, benchmark configurations g4, g4b,
# g8 and the diagnostic g4s) beside the mma.sync ones, then what they do to a whole serve, then session 7's
# open question on spaced serves.
# 0. The CUDA tests a kernel change touches (the review commit's kernel edits, 97ce21c and v9 have not run on a
#    GPU), then the flash table: g4 / g4b / g8 must be within 5e-3 of v1 (another accumulation unit: not
#    bitwise), g4s (V's descriptor offsets swapped) must not be — if it is, the layout reading is the other one.
# 1. The CUDA parity cases with CLEANGATE_FLASH=g4b (every flash launch of the OFT forward, vision included,
#    on the wgmma kernel) against the CPU reference.
# 2. The dense serve with the default kernels and with CLEANGATE_FLASH = g4, g4b, g8 (one process each), then
#    the sparse sweep with the default kernels and with the fastest g configuration of step 2.
# 3. Spaced serves: the dense serve at --gap-ms 200, the PyTorch baseline at 0 and 200 (SM clock logged).
#   run(command="CAP=580 bash benches/gpu/s8b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s8b
export CLEANGATE_KERNEL_CACHE=/tmp/s8b_kcache; mkdir -p "$CLEANGATE_KERNEL_CACHE"
nvidia-smi --query-gpu=timestamp,clocks.sm,power.draw --format=csv,noheader,nounits -lms 100 > "$OUT/clocks.csv" 2>/dev/null &
smi=$!
mark() { echo "$(date +%s.%N) $1" >> "$OUT/phases.txt"; }
gpu_tests_core
gpu_flash_table "v1|v4|v8|v9|g4|g4b|g8|g4s|default"
grep -E "OPTIONAL FAMILY" "$OUT/flash_variants.log" | cut -c1-400
echo "---- parity (CUDA cases) with CLEANGATE_FLASH=g4b"
CLEANGATE_FLASH=g4b CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/parity_tests" --test-threads 1 parity_cuda > "$OUT/parity_g4b.log" 2>&1
echo "rc $?"; grep -hE "^test result|FAILED|panicked at|rel" "$OUT/parity_g4b.log" | head -12
best=default; best_ms=1000
for fl in default g4 g4b g8; do
  mark "dense_$fl"
  CLEANGATE_FLASH=$fl timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_$fl.log" 2>&1
  echo "---- dense, CLEANGATE_FLASH=$fl (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_$fl.log"
  ms=$(grep -E "^  serve " "$OUT/serve_$fl.log" | awk '{print $2}')
  if [ "$fl" != default ] && [ -n "$ms" ] && awk -v a="$ms" -v b="$best_ms" 'BEGIN{exit !(a<b)}'; then best=$fl; best_ms=$ms; fi
done
echo "fastest g configuration: $best ($best_ms ms)"
for fl in default $best; do
  [ "$fl" = default ] || [ "$best" != default ] || continue
  mark "sweep_$fl"
  CLEANGATE_FLASH=$fl timeout 110 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --sweep > "$OUT/sweep_$fl.log" 2>&1
  echo "---- dense + sweep, CLEANGATE_FLASH=$fl (rc $?) at $(el) s"
  grep -E "^  serve |r=0\.9 |r=0\.5 " "$OUT/sweep_$fl.log"
done
left=$(( ${CAP:-580} - $(el) ))
if [ "$left" -gt 150 ]; then
  mark serve_gap200
  timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 --gap-ms 200 > "$OUT/serve_gap200.log" 2>&1
  echo "---- dense default, --gap-ms 200 (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) " "$OUT/serve_gap200.log"
  for gap in 0 200; do
    left=$(( ${CAP:-580} - $(el) )); [ "$left" -gt 70 ] || break
    mark "torch_gap$gap"
    timeout $(( left - 10 )) python3 benches/gpu/torch_baseline.py --iters 30 --gap-ms $gap --json "$OUT/torch_gap$gap.json" \
      > "$OUT/torch_gap$gap.log" 2>&1
    echo "---- PyTorch, --gap-ms $gap (rc $?) at $(el) s"; tail -7 "$OUT/torch_gap$gap.log" | head -3
  done
fi
mark end
kill $smi 2>/dev/null
python3 - "$OUT/clocks.csv" "$OUT/phases.txt" <<'PY'
import sys, datetime
rows = []
for line in open(sys.argv[1]):
    p = [x.strip() for x in line.split(",")]
    try:
        t = datetime.datetime.strptime(p[0], "%Y/%m/%d %H:%M:%S.%f").timestamp()
        rows.append((t, float(p[1]), float(p[2])))
    except (ValueError, IndexError):
        pass
ph = [(float(a), b) for a, b in (l.split() for l in open(sys.argv[2]))]
print("---- SM clock (MHz) and power (W) per phase: mean of the samples above 200 W (the GPU busy)")
for (t0, name), (t1, _) in zip(ph, ph[1:]):
    busy = [r for r in rows if t0 <= r[0] < t1 and r[2] > 200]
    if busy:
        print(f"  {name:<14} {sum(r[1] for r in busy) / len(busy):7.0f} MHz {sum(r[2] for r in busy) / len(busy):6.0f} W ({len(busy)} samples)")
PY

echo "rc:$rcs total $(el) s"
