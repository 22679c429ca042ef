#!/usr/bin/env bash
# Written in session 26 for a later lease (H100; not run). Are the decoder's o- and down-projections L2-bound?
# (CUDA_NOTES, "Why the o and down GEMMs are slow": their 96 × 128 tiles move ≈ 9.3 TB/s of operands from L2 at
# 54 FLOP a byte; QKV and gate/up 7.8–9.6 TB/s at 76–95.) Nsight Compute's SpeedOfLight section on the decoder's
# cuBLASLt kernels of one process (nvjet *_badd_*: o / down with the accumulate epilogue; *_bz_coopA/B_T*: QKV,
# gate/up; the ViTs' names carry a bias or GELU epilogue, session 22's CSV): the service's dense warm-up (605 rows)
# and the "delete primary r = 0.9" arm (375 rows), each graph node profiled on its own, clocks and caches as they are. With the GEMM timing off
# (CLEANGATE_ACC_GEMM_SEARCH=0, CLEANGATE_VISION_TUNE=0) the picks are cuBLASLt's first ones, as in session 22's
# profile, and no tuning launch is profiled. If the o and down rows read ≈ 90 % or more of the L2's peak and QKV's
# clearly less, a kernel with bigger tiles (the notes' 192 × 192, split 3 ways in a cluster) is worth writing.
# Logs packed in $OUT/s27b.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=300 bash benches/gpu/s27b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s27b
gpu_setup s27b
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
ncu_gemms() {  # $1: label, then extra ncu arguments
  local label=$1
  shift
  CLEANGATE_ACC_GEMM_SEARCH=0 CLEANGATE_VISION_TUNE=0 timeout $(( $(cap_left) - 20 )) "$NCU" --graph-profiling node \
    -k 'regex:nvjet.*(_badd_|_bz_coop[AB]_T)' --launch-count 2000 --section SpeedOfLight "$@" --clock-control none \
    --cache-control none --csv --print-units base "$BIN/oft_serve_gpu" --runs 2 --warmup 1 --sweep --arm "delete primary r=0.9" \
    > "$OUT/ncu_$label.csv" 2> "$OUT/ncu_$label.log"
  local rc=$?
  rcs="$rcs ncu_$label=$rc"
  echo "---- ncu $label (rc $rc) at $(el) s"
  return $rc
}
# lts__t_bytes gives the L2's bytes a second as well; where this ncu does not know the metric, SpeedOfLight alone.
if ! ncu_gemms l2 --metrics lts__t_bytes.sum.per_second; then
  grep -iE "metric|error" "$OUT/ncu_l2.log" | head -5
  [ "$(cap_left)" -gt 80 ] && ncu_gemms sol
fi
for f in "$OUT"/ncu_*.csv; do
  echo "---- $(basename "$f")"
  python3 "$here/ncu_gemm_l2.py" "$f"
done
echo "rc:$rcs total $(el) s"
