#!/usr/bin/env bash
# Session 28 (H100): our accumulating GEMM with TMA multicast (s28b: prefetching W into the L2 made it slower, so
# its loads are not latency-bound; cuBLASLt's pick is a 2 x 1 cluster). A cluster of share_x feature tiles shares
# x's boxes, of share_w row tiles W's (acc_gemm::SHARES). 1. the acc_gemm CUDA test (f64 reference, every width,
# split and sharing shape, NaN past the edges, a canary after y); 2. the acc_gemm example: every configuration
# against cuBLASLt, then timing at 145 and 375 rows; 3. the core CUDA tests with the kernel in the tuning.
# 4. (if 1-3 pass, while CAP allows) the target arms' sweep with the kernel in the tuning and without, twice.
#   run(command="CAP=400 bash benches/gpu/s28c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s28c
gpu_setup s28c
CLEANGATE_OWN_GEMM=1 CLEANGATE_CUDA_TESTS=1 timeout 90 "$BIN/kernels_tests" acc_gemm --test-threads 1 > "$OUT/kernels_acc_gemm.log" 2>&1
test_rc=$?
rcs="$rcs acc_test=$test_rc"
grep -E "^test |panicked|test result|left:|right:|rel L2|rror" "$OUT/kernels_acc_gemm.log" | head -20
if [ "$test_rc" != 124 ]; then
  timeout 200 "$BIN/acc_gemm" --rows ${ROWS:-145,375} > "$OUT/acc_gemm.log" 2>&1
  rcs="$rcs acc_gemm=$?"
  grep -E "FAIL|^check:|^acc_gemm|rror" "$OUT/acc_gemm.log" | head -20
  sed -n '/^---- time/,$p' "$OUT/acc_gemm.log" | sed -E 's/ +/ /g'
fi
if [[ "$rcs" == *"acc_test=0 acc_gemm=0"* ]]; then
  gpu_tests_core
  # 4. Issue 6/7's target arms with the kernel in the accumulating GEMMs' timing against cuBLASLt alone, alternated.
  for round in 1 2; do
    [ "$(cap_left)" -gt 40 ] && CLEANGATE_OWN_GEMM=1 SWEEP_TIMEOUT=45 gpu_sweep "own$round" "$BIN" "${TARGET_ARMS[@]}"
    [ "$(cap_left)" -gt 40 ] && SWEEP_TIMEOUT=45 gpu_sweep "cublas$round" "$BIN" "${TARGET_ARMS[@]}"
  done
  echo "---- accumulating GEMM tuning, own1"
  grep -E -A1 "Accumulate" "$OUT/sweep_own1.log" | head -30
fi
# NCU_ONLY=T,N,K,BN,S,SX,SW: one launch of that configuration under ncu (SpeedOfLight, warp state) at the end.
if [ -n "${NCU_ONLY:-}" ]; then
  NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
  CLEANGATE_ACC_GEMM_SEARCH=0 timeout 90 "$NCU" -k 'regex:gemm_acc_hopper' --launch-skip 1 --launch-count 1 --section SpeedOfLight \
    --section WarpStateStats --print-details all --print-units base "$BIN/acc_gemm" --only "$NCU_ONLY" > "$OUT/ncu_only.txt" 2>&1
  echo "---- ncu $NCU_ONLY rc $?"
  grep -E "Duration|Throughput|Stall|Issued Warp" "$OUT/ncu_only.txt" | sed -E 's/ +/ /g' | head -40
fi
echo "rc:$rcs total $(el) s"
