#!/usr/bin/env bash
# Session 9, third call: two changes, each with its switch, against the old behaviour in one call, then the
# spaced-serve question of s8a.sh.
#   a. the tanh-GELU epilogue in the bf16 embedding graph (gpu_vision::fused_gelu: the ViT MLPs' and the
#      projector's GELUs as cuBLASLt epilogues, 53 launches a serve fewer; CLEANGATE_EXACT_GELU=1 = old);
#   b. RMSNorm blocks of 4 chunks a thread (launch::rms_grid_rows: 605 rows in one wave;
#      CLEANGATE_RMSNORM_CHUNKS=1 = old, 2 another point).
# 1. The CUDA tests the change touches (kernels, parity CUDA cases, cuda_graphs: the embedding graph against
#    the op-by-op embedding and the PyTorch parity fixture, bf16 tolerances).
# 2. Dense serve, each its own process: old, a only, a + b (the new defaults), a + b with 2 chunks, then old
#    and a + b again.
# 3. Spaced serves: dense at --gap-ms 200, the PyTorch baseline at 0 and 200, the SM clock logged.
# Each step only with its time left under CAP.
#   run(command="CAP=400 bash benches/gpu/s9b.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s9b
gpu_tests_core
for arm in old:1:1 gelu:0:1 both:0:4 both2:0:2 old_again:1:1 both_again:0:4; do
  IFS=: read -r name exact chunks <<< "$arm"
  [ "$(cap_left)" -gt 40 ] && gpu_dense "$name" "$BIN" CLEANGATE_EXACT_GELU=$exact CLEANGATE_RMSNORM_CHUNKS=$chunks
done
gpu_spaced_serves
echo "rc:$rcs total $(el) s"
