#!/usr/bin/env bash
# Builds the CUDA check binaries on the build machine (no GPU needed) and copies them, debug info stripped,
# into .gpubin/ (git-ignored through .git/info/exclude) for the GPU machine. Then, with the device tool:
#   run(command="bash benches/gpu/cuda_check.sh", carry=[".gpubin"])
set -euo pipefail
cd "$(dirname "$0")/../.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target-e}"
cargo build --release -p cleangate-kernels --examples --tests
test_bin=$(cargo test --release -p cleangate-kernels --no-run 2>&1 | sed -n 's/.*Executable unittests src\/lib.rs (\(.*\))/\1/p' | head -1)
[ -n "$test_bin" ] || { echo "could not find the kernels unit-test binary" >&2; exit 1; }
grep -qxF '/.gpubin/' .git/info/exclude 2>/dev/null || echo '/.gpubin/' >> .git/info/exclude
mkdir -p .gpubin
objcopy --strip-debug "$CARGO_TARGET_DIR/release/examples/cuda_check" .gpubin/cuda_check
objcopy --strip-debug "$test_bin" .gpubin/kernels_tests
ls -la .gpubin
