#!/usr/bin/env bash
# Builds the CUDA check binaries on the build machine (no GPU needed) and copies them, debug info stripped,
# into .gpubin/ (git-ignored through .git/info/exclude) for the GPU machine. Then, with the device tool:
#   run(command="bash benches/gpu/cuda_check.sh", carry=[".gpubin"])
#   run(command="bash benches/gpu/oft_dense.sh", carry=[".gpubin"])
# .gpubin/: cuda_check, kernels_tests (kernels unit tests), parity_tests (tests/parity.rs, incl. the
# parity_cuda_* tests), oft_serve_gpu (the dense OFT serve benchmark).
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-e}"
cargo build --release -p cleangate-kernels --examples --tests
test_bin=$(cargo test --release -p cleangate-kernels --no-run 2>&1 | sed -n 's/.*Executable unittests src\/lib.rs (\(.*\))/\1/p' | head -1)
[ -n "$test_bin" ] || { echo "could not find the kernels unit-test binary" >&2; exit 1; }
cargo build --release -p cleangate-benches --bin oft_serve_gpu
parity_bin=$(cargo test --release -p cleangate-service --test parity --no-run 2>&1 | sed -n 's/.*Executable tests\/parity.rs (\(.*\))/\1/p; s/.*Executable \.\.\/tests\/parity.rs (\(.*\))/\1/p' | head -1)
[ -n "$parity_bin" ] || { echo "could not find the parity test binary" >&2; exit 1; }
grep -qxF '/.gpubin/' .git/info/exclude 2>/dev/null || echo '/.gpubin/' >> .git/info/exclude
mkdir -p .gpubin
objcopy --strip-debug "$CARGO_TARGET_DIR/release/examples/cuda_check" .gpubin/cuda_check
objcopy --strip-debug "$test_bin" .gpubin/kernels_tests
objcopy --strip-debug "$parity_bin" .gpubin/parity_tests
objcopy --strip-debug "$CARGO_TARGET_DIR/release/oft_serve_gpu" .gpubin/oft_serve_gpu
ls -la .gpubin
