#!/usr/bin/env bash
# Session 22, first call (H100): the decoder's RMSNorm weights folded into the QKV and gate/up matrices
# (`llama::fold_norms`, on by default; CLEANGATE_NORM_FOLD=0 is the previous decoder), and session 21's retired-KV-base
# change measured at last. .gpubin: bins.tar.xz = this commit, old.tar.xz = ac6757c's (before the retire change).
# In order:
#   1. every CUDA test body (cuda_graphs' folded_norm_graphs_match_the_unfolded_graphs among them);
#   2. issue 6's sweep, fold on / off alternated twice (one process each);
#   3. vc+refresh in rollout, 150 serves: new / new with CLEANGATE_NORM_FOLD=0 / old, alternated twice while CAP
#      allows. new-fold-off against old isolates the retire change, new against new-fold-off the fold.
# Predicted: the fold takes 64 norm launches out of a pass: LLM −0.15 to −0.30 ms (the norms were ≈ 4–5 µs each,
# the rope and SwiGLU kernels gain a row reduction and the rope kernel v's read and write); serve p50 the same.
# The retire change: vc+refresh A p50 −0.05 to −0.15 ms. Logs packed in $OUT/s22a.tar.xz, printout $OUT/stdout.txt.
#   run(command="CAP=480 bash benches/gpu/s22a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s22a
gpu_setup s22a
gpu_tests
gpu_clock_start
gpu_sweep fold_1 "$BIN"
CLEANGATE_NORM_FOLD=0 gpu_sweep nofold_1 "$BIN" > /dev/null
gpu_sweep fold_2 "$BIN" > /dev/null
CLEANGATE_NORM_FOLD=0 gpu_sweep nofold_2 "$BIN" > /dev/null
for f in fold_1 nofold_1 fold_2 nofold_2; do
  grep -E "^  (dense|vc\+refresh|vp\+refresh|delete primary r=0.9 |reuse primary r=0.9 |delete all r=0.9 |reuse all r=0.9 )" \
    "$OUT/sweep_$f.log" | sed "s/^/  $f: /"
done
for round in 1 2; do
  for b in new nofold old; do
    [ "$(cap_left)" -gt 50 ] || break 2
    case $b in
      new) gpu_rollout_short "new_$round" "$BIN" 150 vc+refresh ;;
      nofold) gpu_rollout_short "nofold_$round" "$BIN" 150 vc+refresh CLEANGATE_NORM_FOLD=0 ;;
      old) gpu_rollout_short "old_$round" "$BIN/old" 150 vc+refresh ;;
    esac
  done
done
gpu_clock_summary
echo "rc:$rcs total $(el) s"
