#!/usr/bin/env bash
# The project's test command (README: "Test"). Run tools/setup.sh once first.
#
# Runs every Rust test (unit, integration on the real emulator, parity against
# the committed reference fixtures, doctests), the library examples, and the
# Python tools' tests. Long runs (a full 50-episode evaluation, benchmarks)
# are not part of it: see the README.
set -euo pipefail
cd "$(dirname "$0")/.."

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
