#!/usr/bin/env bash
# Session 27: where does our accumulating GEMM's main loop lose half the tensor cores' rate? (s27e: ptxas keeps its
# four HGMMA a stage in one group, no serialisation, no spills at widths 128 / 192.) Nsight Compute on one launch each
# of cuBLASLt's heuristic pick (CLEANGATE_ACC_GEMM_SEARCH=0) and ours at the 375-row o-projection (128 × 128 tiles,
# unsplit, and 128 × 192 split 2): SpeedOfLight, memory workload, warp state (stall reasons), launch and occupancy.
# Needs .gpubin/bins.tar.xz from prep_cuda_check.sh (its acc_gemm example, with `--only`).
#   run(command="bash benches/gpu/s27f.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 1
OUT_BACK="${OUT_BACK:-${OUT:-/tmp/s27f_back}}"
mkdir -p "$OUT_BACK"
NCU="$(command -v ncu || echo /usr/local/cuda/bin/ncu)"
tar xJf .gpubin/bins.tar.xz -C .gpubin acc_gemm || exit 1
export CLEANGATE_KERNEL_CACHE=/tmp/s27f_kcache CLEANGATE_ACC_GEMM_SEARCH=0
for cfg in 375,4096,4096,128,1 375,4096,4096,192,2; do
  tag=${cfg//,/_}
  timeout 100 "$NCU" -k 'regex:gemm_acc_hopper|nvjet' --launch-skip 2 --launch-count 2 --section SpeedOfLight \
    --section MemoryWorkloadAnalysis --section WarpStateStats --section LaunchStats --section Occupancy \
    --print-units base .gpubin/acc_gemm --only "$cfg" > "$OUT_BACK/ncu_$tag.txt" 2>&1
  echo "---- $cfg rc $?"
  grep -E "^  [a-z_]+.*\(|Duration|Throughput|Compute \(SM\)|L2 Cache Throughput|DRAM Throughput|Stall|Warp Cycles Per Issued|Issued Warp|Registers Per|Achieved Occupancy|Shared Memory Configuration|Block Limit" "$OUT_BACK/ncu_$tag.txt" | head -60
done
