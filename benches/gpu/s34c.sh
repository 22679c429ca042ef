#!/usr/bin/env bash
# Session 34 (H100): s34a's A/B again, on the binaries it meant to compare (s34a's "new" archive was 1d2f0ca's: the
# build reused the old worktree's artifacts, see RESULTS). old = 1d2f0ca + the decoder-wait diagnostic (eecce48
# cherry-picked), new = main (15fd200's serial host work + the diagnostic). (1) CUDA tests: the kernels' image tests
# (the card's crop against the CPU's serial one), skip_mechanisms (the host crop against the graph's, primary view
# alone too; the deferred pruner serve and its decoder wait), refresh_engine; (2) the two refresh arms in rollout
# (100 serves an arm over two sessions, W = 400 ms, no contention phase), old / new / old / new, one process each,
# with the decoder's wait for the host in the stage lines; (3) the target arms' sweep, new then old.
#   (worktree of 1d2f0ca + eecce48, its own build) PREP_NAME=old bash benches/gpu/prep_cuda_check.sh → .gpubin/old.tar.xz
#   CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh  (check that it compiled /work/main's crates)
#   run(command="CAP=380 bash benches/gpu/s34c.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s34c
gpu_setup s34c
gpu_tests_serve_host
gpu_clock_start
gpu_rollout_ab 2 75
gpu_sweep_ab 32
gpu_clock_summary
echo "rc:$rcs total $(el) s"
