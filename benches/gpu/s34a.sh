#!/usr/bin/env bash
# Session 34 (H100): the serve path's host work without the rayon pool (15fd200: VLA-Cache's pixel term crops the
# primary view alone, serially; integer patch cosines; VLA-Pruner's distances serial with AVX) against 1d2f0ca. The
# bet: in rollout (a serve every 200 ms) the pool's threads and the host itself are cold, and the host work that must
# end before the decoder's launch (vc+refresh: the crop and cosines, during the vision stage; vp+refresh: the
# diversity filter, during layers 0–2) ran past the GPU's, which the LLM stage then counts (s33d: rollout LLM 8.92 /
# 8.98 ms against the sweep's 8.57 / 8.56 on one machine; vp+refresh's gate host time 3.60 against 3.27).
# (1) CUDA tests: the kernels' image tests (the card's crop against the CPU's), skip_mechanisms (the host crop
# against the graph's; the deferred pruner serve), refresh_engine; (2) the two refresh arms in rollout (100 serves an
# arm over two sessions, W = 400 ms, no contention phase), old / new / old / new, one process each; (3) the target
# arms' sweep, new then old.
#   (1d2f0ca's bins as .gpubin/old.tar.xz) CARGO_TARGET_DIR=target-g bash benches/gpu/prep_cuda_check.sh
#   run(command="CAP=420 bash benches/gpu/s34a.sh", carry=[".gpubin"], kind="nvidia-h100-x1")
# Ran once (09:21 UTC) with both archives 1d2f0ca's (the "new" build reused the worktree's artifacts; RESULTS session 34):
# its rows are four processes of one binary. s34c.sh is the A/B it meant to be. Its loops are common.sh's functions
# since (the same runs; as run, neither skip threshold was reached).
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
source "$here/common.sh"
gpu_packed_out s34a
gpu_setup s34a
gpu_tests_serve_host
gpu_clock_start
gpu_rollout_ab 2 110
gpu_sweep_ab 65
gpu_clock_summary
echo "rc:$rcs total $(el) s"
