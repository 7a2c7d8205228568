#!/usr/bin/env bash
# The project's test command (README: "Test"). Run tools/setup.sh once first.
#
# Runs every Rust test (unit, integration on the real emulator, parity against
# the committed reference fixtures, doctests), the library examples, and the
# Python tools' tests. Long runs (a full 50-episode evaluation, benchmarks)
# are not part of it: see the README.
#
# --aarch64: instead, build the workspace for 64-bit ARM and run its tests
# under qemu-user (the portable kernels on a CPU without the x86 ones; needs
# `tools/setup.sh --aarch64`; slow: everything runs emulated).
# --jpeg-c-only: instead, build libjpeg-turbo without its SIMD code (a second
# build of the rollout crate in target/jpeg-c-only) and run the JPEG test
# against TensorFlow's pixels on it (the default run covers libjpeg-turbo's C
# code paths through JSIMD_FORCENONE; this checks a build that has no other).
set -euo pipefail
cd "$(dirname "$0")/.."

case "${1:-}" in
    "") ;;
    --aarch64)
        for tool in aarch64-linux-gnu-gcc aarch64-linux-gnu-g++ qemu-aarch64; do
            command -v "$tool" >/dev/null || {
                echo "test.sh: error: --aarch64 needs $tool (run tools/setup.sh --aarch64)" >&2; exit 2; }
        done
        # The binaries load Debian's arm64 libraries (multiarch, from
        # setup.sh); qemu's -L with the cross sysroot instead hung a test.
        [ -e /lib/ld-linux-aarch64.so.1 ] || {
            echo "test.sh: error: --aarch64 needs /lib/ld-linux-aarch64.so.1 (libc6:arm64; run tools/setup.sh --aarch64)" >&2; exit 2; }
        export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
        export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER=qemu-aarch64
        echo "== cargo test (workspace, aarch64 under qemu-user)"
        # The CLI's end-to-end tests start its binaries as child processes,
        # which the host cannot execute without a binfmt_misc entry for ARM;
        # here they are built, and the CLI's unit tests run.
        cargo test --workspace --all-targets --target aarch64-unknown-linux-gnu --exclude mtro-cli
        cargo test -p mtro-cli --lib --bins --target aarch64-unknown-linux-gnu
        cargo test -p mtro-cli --tests --no-run --target aarch64-unknown-linux-gnu
        exit 0 ;;
    --jpeg-c-only)
        echo "== JPEG round trip vs TensorFlow, libjpeg-turbo built without SIMD"
        export CMAKE_TOOLCHAIN_FILE="$PWD/tools/jpeg-c-only.cmake" CARGO_TARGET_DIR="$PWD/target/jpeg-c-only"
        cargo test -p rollout --test jpeg_tensorflow
        # the build must really lack the SIMD code (a SIMD build links jsimd_*_sse2)
        bin=$(ls -t "$CARGO_TARGET_DIR"/debug/deps/jpeg_tensorflow-* | grep -v '\.d$' | head -1)
        if nm "$bin" | grep -q 'jsimd_.*_sse2'; then
            echo "test.sh: error: $bin still has libjpeg-turbo's SIMD code" >&2; exit 1
        fi
        echo "libjpeg-turbo without SIMD: the round trip matches TensorFlow's"
        exit 0 ;;
    *) echo "test.sh: error: unknown option $1 (expected --aarch64, --jpeg-c-only or nothing)" >&2; exit 2 ;;
esac

echo "== cargo test (workspace)"
cargo test --workspace --all-targets
cargo test --workspace --doc

echo "== examples"
for ex in custom_env custom_strategy batched_agents; do
    echo "-- example $ex"
    cargo run --quiet --profile test --example "$ex"
done

echo "== python tools"
python3 -m pytest tools/tests -q -p no:cacheprovider
