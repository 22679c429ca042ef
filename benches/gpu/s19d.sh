#!/usr/bin/env bash
# Session 19's fourth call (H100): per-kernel GPU time of one "reuse all r=0.7" serve with the old binaries
# (194e343, LLM 7.51–7.67 ms in s19a/s19b) and this commit's (8.01–8.14 ms; the same CUDA sources and, by s19c's
# plan dump, GEMM plans, with or without the service's warm-up), to find what takes the extra ≈ 0.45 ms. The new
# binaries run with --no-service-warm-up (s19c: as slow without it), since under ncu the warm-up's vision search
# (≈ 100 embeddings of ≈ 200 kernels, each profiled alone) outlasted the 180 s it was given (session 19's run).
# profile.sh's method (ncu, each graph node alone, gpu__time_duration only, clocks and caches as they are), the
# arm's last serve summarised per kernel name for both, then the names whose time differs most. Logs packed in
# $OUT/s19d.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=420 bash benches/gpu/s19d.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s19d
gpu_setup s19d
# The core CUDA tests first (cuda_graphs has staged_kv_base_is_the_base_the_serve_names, written in session 19).
gpu_tests_core
gpu_clock_start
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
for which in new old; do
  bin="$BIN"; extra=(--no-service-warm-up); [ "$which" = old ] && { bin="$BIN/old"; extra=(); }
  # Each ≤ 150 s (the old half took 90 in session 19), the new half leaving the old at least half of the rest.
  [ "$which" = new ] && limit=$(( ($(cap_left) - 20) / 2 ))
  [ "$which" = old ] && limit=$(( $(cap_left) - 20 ))
  [ "$limit" -gt 150 ] && limit=150
  echo "---- ncu, $which binaries, limit $limit s, at $(el) s"
  timeout "$limit" "$NCU" --graph-profiling node --metrics gpu__time_duration.sum --clock-control none \
    --cache-control none --csv --print-units base "$bin/oft_serve_gpu" --runs 2 --warmup 1 --sweep \
    --arm "reuse all r=0.7" "${extra[@]}" > "$OUT/ncu_$which.csv" 2> "$OUT/ncu_$which.log"
  echo "ncu $which rc=$? at $(el) s"
done
python3 benches/gpu/ncu_serve.py diff "$OUT/ncu_new.csv" "$OUT/ncu_old.csv"
# Then, as time allows: issue 6's sweep with the new binaries, plain, with CLEANGATE_PDL=1 (programmatic dependent
# launch in the graphs: −0.06 ms on the H200 in session 14; never run on an H100) and with CLEANGATE_PRESTAGE=1
# (session 19: a reuse serve's KV-base copy, 134 MB primary / 268 MB both views, queued beside the vision stage;
# the sweep's bases never change, so there the staging buffer's memory already skips the copy and the switch
# should change nothing); then vc+refresh in rollout (a new base every serve) without and with the switch.
# Predicted for the switch: vc+refresh serve p50 −0.05 to −0.15 ms.
if [ "$(cap_left)" -gt 120 ]; then
  gpu_sweep new "$BIN"
  export CLEANGATE_PDL=1
  gpu_sweep pdl "$BIN"
  unset CLEANGATE_PDL
else
  echo "---- PDL sweep skipped: $(cap_left) s left"
fi
if [ "$(cap_left)" -gt 60 ]; then
  export CLEANGATE_PRESTAGE=1
  gpu_sweep prestage "$BIN"
  unset CLEANGATE_PRESTAGE
fi
if [ "$(cap_left)" -gt 150 ]; then
  for v in 0 1; do
    gpu_rollout_short "prestage$v" "$BIN" 100 vc+refresh CLEANGATE_PRESTAGE=$v
  done
fi
gpu_clock_summary
echo "rc:$rcs total $(el) s"
