#!/usr/bin/env bash
# Builds the CUDA check binaries on the build machine (no GPU needed) and copies them, debug info stripped,
# into .gpubin/ (git-ignored through .git/info/exclude) for the GPU machine. Then, with the device tool:
#   run(command="bash benches/gpu/cuda_check.sh", carry=[".gpubin"])
#   run(command="bash benches/gpu/oft_dense.sh", carry=[".gpubin"])
#   run(command="bash benches/gpu/graphs.sh", carry=[".gpubin"])
# .gpubin/: cuda_check, vit_gemms (the batched ViT GEMM benchmark), acc_gemm (our accumulating GEMM: check and timing), kernels_tests (kernels unit tests), <name>_tests for the service test targets below
# (parity, cuda_graphs, skip_mechanisms, refresh_engine: their CUDA bodies run with CLEANGATE_CUDA_TESTS=1),
# oft_serve_gpu (the OFT serve benchmark and skip sweep), rollout_gpu (the in-rollout refresh benchmark), cleangate
# (the service binary: its start-up on the card).
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-e}"
# Cargo hashes workspace crates by their path inside the workspace, not the checkout's, and judges them fresh by the
# sources' times: a target directory last built from another checkout (a worktree of the baseline) hands its
# artifacts to this one unless this checkout's sources are newer (session 34's s34a compared the baseline with
# itself that way). So a directory changing checkouts rebuilds the workspace's crates.
mkdir -p "$CARGO_TARGET_DIR"
owner="$CARGO_TARGET_DIR/.cleangate-checkout"
if [ -f "$owner" ] && [ "$(cat "$owner")" != "$PWD" ]; then
  echo "prep: $CARGO_TARGET_DIR was last built from $(cat "$owner"): rebuilding this checkout's crates" >&2
  find kernels service benches client shm-schema tests -name '*.rs' -exec touch {} +
fi
echo "$PWD" > "$owner"
cargo build --release -p cleangate-kernels --examples --tests
test_bin=$(cargo test --release -p cleangate-kernels --no-run 2>&1 | sed -n 's/.*Executable unittests src\/lib.rs (\(.*\))/\1/p' | head -1)
[ -n "$test_bin" ] || { echo "could not find the kernels unit-test binary" >&2; exit 1; }
cargo build --release -p cleangate-benches --bin oft_serve_gpu --bin rollout_gpu
cargo build --release -p cleangate-service --bin cleangate
# (git's own path for it: in a worktree .git is a file, and the exclude file is the main checkout's)
exclude="$(git rev-parse --git-path info/exclude)"
mkdir -p "$(dirname "$exclude")"
grep -qxF '/.gpubin/' "$exclude" 2>/dev/null || echo '/.gpubin/' >> "$exclude"
mkdir -p .gpubin
# Staged outside .gpubin and moved in as one archive at the end, so a device call that carries .gpubin while
# this runs never sees loose binaries or half an archive. PREP_NAME (default bins) names the archive.
stage="$CARGO_TARGET_DIR/gpubin-stage"
rm -rf "$stage" && mkdir -p "$stage"
for t in parity cuda_graphs skip_mechanisms refresh_engine; do
  bin=$(cargo test --release -p cleangate-service --test "$t" --no-run 2>&1 \
    | sed -n "s/.*Executable \.\.\/tests\/$t.rs (\(.*\))/\1/p; s/.*Executable tests\/$t.rs (\(.*\))/\1/p" | head -1)
  [ -n "$bin" ] || { echo "could not find the $t test binary" >&2; exit 1; }
  objcopy --strip-all "$bin" "$stage/${t}_tests"
done
objcopy --strip-all "$CARGO_TARGET_DIR/release/examples/cuda_check" "$stage/cuda_check"
objcopy --strip-all "$CARGO_TARGET_DIR/release/examples/vit_gemms" "$stage/vit_gemms"
objcopy --strip-all "$CARGO_TARGET_DIR/release/examples/acc_gemm" "$stage/acc_gemm"
objcopy --strip-all "$test_bin" "$stage/kernels_tests"
objcopy --strip-all "$CARGO_TARGET_DIR/release/oft_serve_gpu" "$stage/oft_serve_gpu"
objcopy --strip-all "$CARGO_TARGET_DIR/release/rollout_gpu" "$stage/rollout_gpu"
objcopy --strip-all "$CARGO_TARGET_DIR/release/cleangate" "$stage/cleangate"
# One xz archive (the loose binaries are ~45 MB; the device tool carries 64 MiB with the tree).
(cd "$stage" && tar cJf "../${PREP_NAME:-bins}.tar.xz" cuda_check vit_gemms acc_gemm oft_serve_gpu rollout_gpu cleangate *_tests)
mv "$CARGO_TARGET_DIR/${PREP_NAME:-bins}.tar.xz" ".gpubin/${PREP_NAME:-bins}.tar.xz"
rm -rf "$stage"
ls -la .gpubin
