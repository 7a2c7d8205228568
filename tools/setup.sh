#!/usr/bin/env bash
# Installs what building and testing mtro needs on a fresh Debian machine:
# the emulator's build tools, and the Python packages of tools/ (which also
# bring the Atari ROMs, shipped inside the ale-py wheel).
set -euo pipefail
cd "$(dirname "$0")/.."

# --bench: also the benchmark baseline's packages (JAX for the CPU, used by
# tools/bench_reference.py and tools/bench.sh); the default setup has no JAX.
# --aarch64: also a cross compiler and qemu-user, for `tools/test.sh --aarch64`
# (the whole test suite built for 64-bit ARM and run under emulation).
BENCH=0 AARCH64=0
for arg in "$@"; do
    case "$arg" in
        --bench) BENCH=1 ;;
        --aarch64) AARCH64=1 ;;
        *) echo "setup.sh: error: unknown option $arg (expected --bench, --aarch64 or nothing)" >&2; exit 2 ;;
    esac
done

SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi

# --- system packages --------------------------------------------------------
# cmake + a C++ compiler build the ALE 0.6 that the ale-sys crate vendors.
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends cmake g++ zlib1g-dev pkg-config >/dev/null
# nasm: SIMD code of the libjpeg-turbo that turbojpeg-sys builds for the rollout
# crate's JPEG round trip (optional: without it the C code gives the same pixels).
$SUDO apt-get install -y -qq --no-install-recommends nasm >/dev/null

if [ "$AARCH64" = 1 ]; then
    # zlib for ARM (the emulator links it) and the arm64 C libraries the test
    # binaries load under qemu come from Debian's arm64 archive (multiarch).
    $SUDO dpkg --add-architecture arm64
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq --no-install-recommends gcc-aarch64-linux-gnu g++-aarch64-linux-gnu \
        libc6-dev-arm64-cross qemu-user zlib1g-dev:arm64 libstdc++6:arm64 >/dev/null
fi

# --- Rust targets -------------------------------------------------------------
# The 64-bit ARM standard library: CI lints the engine's crates for a CPU
# without any of the x86 kernels, so the portable fallback keeps building.
rustup target add aarch64-unknown-linux-gnu

# --- Rust tools ---------------------------------------------------------------
# cargo-machete: CI's check for dependencies no crate uses. Pinned: 0.10 needs
# a newer Rust than this toolchain.
if ! cargo machete --version 2>/dev/null | grep -q '^0\.9\.1$'; then
    cargo install --quiet --locked cargo-machete --version 0.9.1
fi

# --- Python packages --------------------------------------------------------
python3 -m pip install -q --disable-pip-version-check -r tools/requirements.txt
if [ "$BENCH" = 1 ]; then
    python3 -m pip install -q --disable-pip-version-check -r tools/requirements-bench.txt
fi

echo "setup: done (ROMs: $(python3 -c 'import ale_py, os; print(os.path.join(os.path.dirname(ale_py.__file__), "roms"))'))"
