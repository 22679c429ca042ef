#!/usr/bin/env bash
# Session 7, first call: the CUDA tests of aa14e6b (the in-place RoPE kernel and the GPU stage clocks had not
# run on a GPU); the flash configuration table (v8, the lean tile loader, for the first time); the SASS opcode
# histogram of the 605-row flash kernel (the NVRTC cubin from the disk cache, cuobjdump), to see what its
# ~1080 instructions per warp and key tile are (ncu: 128 of them are HMMA); the dense serve with the GPU
# stage clocks; the PyTorch baseline; with time left under CAP, the per-kernel profile of one dense serve.
#   run(command="CAP=560 bash benches/gpu/s7a.sh", carry=[".gpubin"])
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_setup s7a
gpu_tests
echo "tests done at $(el) s"
export CLEANGATE_KERNEL_CACHE="$OUT/kcache"
mkdir -p "$CLEANGATE_KERNEL_CACHE"
gpu_flash_table
bash "$here/sass_hist.sh" "$CLEANGATE_KERNEL_CACHE" "$OUT/sass" attention_flash_w5_bf16_d128 attention_flash_v8_bf16_d128 \
  attention_flash_w8_bf16_d64
timeout 100 "$BIN/oft_serve_gpu" --runs 20 --warmup 3 > "$OUT/serve_new.log" 2>&1
echo "---- dense, launcher's choice (rc $?) at $(el) s"; grep -E "^  (vision|llm|head|serve) |stage clock" "$OUT/serve_new.log"
gpu_torch
echo "measurements done at $(el) s"
gpu_profile "${CAP:-560}"
echo "rc:$rcs total $(el) s"
