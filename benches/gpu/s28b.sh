#!/usr/bin/env bash
# Session 28 (H100): is our accumulating GEMM starved by the latency of W's loads from HBM? s28a's profile: at the
# 375-row o shape it reads the same 42 MB from DRAM as cuBLASLt's pick, at 0.98 TB/s against 1.65, with
# 4-6 stages of 32-48 KB in flight a CTA. Variants of one binary (`acc_gemm::Knobs`, CLEANGATE_ACC_GEMM_KNOBS):
# W's boxes prefetched into the L2 PF k-tiles ahead (cp.async.bulk.prefetch.tensor), x's too, 7 stages at width
# 128. Each: the acc_gemm CUDA tests (f64 reference, every width and split), then the acc_gemm example's timing at
# 145 and 375 rows (graphs of 20 launches, weights rotated past the L2) against cuBLASLt's pick; then ncu's
# stall breakdown for the baseline and one prefetch variant at the 375-row o shape.
#   run(command="bash benches/gpu/s28b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s28b
KNOBS_LIST=${KNOBS_LIST:-"base pf=12 pf=24 pf=64 st128=7 st128=7,pf=24 pf=24,pfx=1 pf=172"}
for kn in $KNOBS_LIST; do
  k="$kn"; [ "$k" = base ] && k=""
  tag=${kn//[,=]/_}
  CLEANGATE_ACC_GEMM_KNOBS="$k" CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 60 "$BIN/kernels_tests" acc_gemm \
    --test-threads 1 > "$OUT/test_$tag.log" 2>&1
  trc=$?
  CLEANGATE_ACC_GEMM_KNOBS="$k" timeout 90 "$BIN/acc_gemm" --time-only --rows 145,375 > "$OUT/time_$tag.log" 2>&1
  arc=$?
  echo "==== $kn  test rc $trc ($(grep -h '^test result' "$OUT/test_$tag.log" | cut -c1-40))  time rc $arc  [$(el) s]"
  grep -E "cuBLASLt|own|not loaded|rror" "$OUT/time_$tag.log" | grep -v best | sed -E 's/ +/ /g' | cut -c1-80
done
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
export CLEANGATE_ACC_GEMM_SEARCH=0
for kn in base pf=64; do
  k="$kn"; [ "$k" = base ] && k=""
  CLEANGATE_ACC_GEMM_KNOBS="$k" timeout 120 "$NCU" -k 'regex:gemm_acc_hopper' --launch-skip 1 --launch-count 1 \
    --section WarpStateStats --section ComputeWorkloadAnalysis --section SchedulerStats --section MemoryWorkloadAnalysis_Tables \
    --print-details all --print-units base "$BIN/acc_gemm" --only 375,4096,4096,128,1 > "$OUT/ncu_${kn//=/_}.txt" 2>&1
  echo "---- ncu $kn rc $? [$(el) s]"
  grep -iE "stall|Issue Slot|Eligible|Active Warps|Pipe|Tensor|No Eligible|Duration" "$OUT/ncu_${kn//=/_}.txt" | grep -v "^ *OPT\|^ *INF" | sed -E 's/ +/ /g' | head -40
done
