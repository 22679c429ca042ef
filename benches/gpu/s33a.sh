#!/usr/bin/env bash
# Session 33 (H100): the ViTs' attention on TMA loads and wgmma (attention_flash_tmav: DINOv2 d 64, SigLIP d 72, both
# views in grid z; on by default, CLEANGATE_VISION_TMA=0 the A/B), and the key split's merge by columns (branch
# s32-split-merge's patch on main, as .gpubin/sm.tar.xz). (1) ptxas' report on the TMA family; (2) every kernels CUDA
# test and the four service suites on the new binaries (main's ft_swz epilogue is in them: not run on a card before);
# (3) the target arms: main (old), new, new with the vision kernels off, main + split-merge (sm), one process each;
# (4) the short flash tables, new then sm, with the time left.
#   PREP_NAME=old (main a49778a), PREP_NAME=sm (main + split_merge.patch), then this tree:
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=430 bash benches/gpu/s33a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s33a
gpu_setup s33a
mkdir -p "$BIN/sm" && tar xJf "$BIN/sm.tar.xz" -C "$BIN/sm"
gpu_ptxas_tma
CLEANGATE_CUDA_TESTS=1 timeout 100 "$BIN/kernels_tests" --test-threads 4 > "$OUT/kernels_tests.log" 2>&1
rcs="$rcs kernels=$?"
SUITE_TIMEOUT=90 gpu_service_suites
grep -hE "^test result|FAILED|panicked at" "$OUT"/{kernels,parity,cuda_graphs,skip_mechanisms,refresh_engine}_tests.log | head -14
echo "tests done at $(el) s"
vis_ok=1
case "$rcs" in *=[1-9]*) vis_ok=0; echo "a test failed: the new binaries' arms run with CLEANGATE_VISION_TMA=0 only" ;; esac
sweep() {  # label bin [VAR=VALUE...]
  local label=$1 bin=$2
  shift 2
  env "$@" timeout 90 "$bin/oft_serve_gpu" --runs 20 --warmup 3 --sweep --gap-ms 20 "${TARGET_ARMS[@]}" > "$OUT/sweep_$label.log" 2>&1
  rcs="$rcs sweep_$label=$?"
  echo "== $label at $(el) s"; grep -E "^  (dense|vc|vp|reuse|delete)" "$OUT/sweep_$label.log" | cut -c1-110
}
sweep old "$BIN/old"
[ "$vis_ok" = 1 ] && sweep new "$BIN"
sweep novis "$BIN" CLEANGATE_VISION_TMA=0
sweep sm "$BIN/sm"
[ "$vis_ok" = 1 ] && [ "$(cap_left)" -gt 60 ] && sweep new2 "$BIN"
if [ "$(cap_left)" -gt 70 ]; then
  CLEANGATE_FLASH_TABLE=short FLASH_TIMEOUT=$(( $(cap_left) - 10 > 110 ? 110 : $(cap_left) - 10 )) gpu_flash_table "v1|default|tma[12]s?"
fi
if [ "$(cap_left)" -gt 70 ]; then
  CLEANGATE_FLASH_TABLE=short timeout $(( $(cap_left) - 10 )) "$BIN/sm/cuda_check" --flash-variants > "$OUT/flash_variants_sm.log" 2>&1
  echo "---- sm flash table (rc $?)"
  grep -E "^flash (default|tma[12]s?) " "$OUT/flash_variants_sm.log" | sed -E 's/ +min [0-9.]+ ms//; s/\(attention_flash_/(/' | cut -c1-130
fi
echo "rc:$rcs total $(el) s"
