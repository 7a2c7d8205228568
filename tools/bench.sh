#!/usr/bin/env bash
# Side-by-side per-step latency: the Python reference under jax.jit
# (tools/bench_reference.py) against the engine (mgdt-bench: exact, fast and
# candle modes), on the SAME random weights file, in one run, with the machine
# and its load named.
#
# Usage: tools/bench.sh [--size tiny|200m] [--steps N] [--warmup K]
#                       [--batch 1,8,32] [--modes exact,fast,candle]
#                       [--markdown FILE] [--keep DIR]
#   --size      random model size (default 200m)
#   --steps     timed steps per (mode, batch) (default 5)
#   --warmup    untimed steps before them (default 1)
#   --batch     batch sizes (default 1,8)
#   --modes     engine modes (default exact,fast,candle)
#   --markdown  also write the markdown table to FILE
#   --keep      keep the weights and both JSON files in DIR
# Environment: PYTHON (default python3; needs tools/requirements-bench.txt),
# CARGO_TARGET_DIR (where mgdt-bench is built).
set -euo pipefail
cd "$(dirname "$0")/.."

size=200m steps=5 warmup=1 batch=1,8 modes=exact,fast,candle markdown="" keep=""
usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; }
need() { [ $# -ge 2 ] && [ -n "$2" ] || { echo "bench.sh: error: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
    case "$1" in
        --size) need "$@"; size=$2; shift 2 ;;
        --steps) need "$@"; steps=$2; shift 2 ;;
        --warmup) need "$@"; warmup=$2; shift 2 ;;
        --batch) need "$@"; batch=$2; shift 2 ;;
        --modes) need "$@"; modes=$2; shift 2 ;;
        --markdown) need "$@"; markdown=$2; shift 2 ;;
        --keep) need "$@"; keep=$2; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "bench.sh: error: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done
case "$size" in tiny|200m) ;; *) echo "bench.sh: error: --size expects tiny or 200m, found $size" >&2; exit 2 ;; esac
case "$steps" in ''|*[!0-9]*|0) echo "bench.sh: error: --steps expects an integer >= 1, found $steps" >&2; exit 2 ;; esac
case "$warmup" in ''|*[!0-9]*) echo "bench.sh: error: --warmup expects an integer >= 0, found $warmup" >&2; exit 2 ;; esac

PYTHON=${PYTHON:-python3}
if ! "$PYTHON" -c 'import jax' 2>/dev/null; then
    echo "bench.sh: error: $PYTHON cannot import jax; install tools/requirements-bench.txt (tools/setup.sh --bench) or set PYTHON" >&2
    exit 2
fi

echo "== building mgdt-bench (release)"
cargo build --release --quiet -p mtro-cli --bin mgdt-bench
bin="${CARGO_TARGET_DIR:-target}/release/mgdt-bench"

if [ -n "$keep" ]; then
    mkdir -p "$keep"; work=$keep
else
    work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
fi
weights="$work/random-$size.safetensors"
"$bin" --save-random "$weights" --random-size "$size" --seed 0

load_start=$(cut -d' ' -f1-3 /proc/loadavg)
echo "== reference (JAX jit), batch $batch"
"$PYTHON" tools/bench_reference.py --weights "$weights" --batch "$batch" \
    --steps "$steps" --warmup "$warmup" --json "$work/reference.json"
echo "== engine ($modes), batch $batch"
"$bin" --weights "$weights" --batch "$batch" --mode "$modes" \
    --steps "$steps" --warmup "$warmup" --json "$work/engine.json"
load_end=$(cut -d' ' -f1-3 /proc/loadavg)

cpu=$(lscpu 2>/dev/null | sed -n 's/^Model name: *//p' | head -n1)
isa=$(grep -m1 -o -w -E 'avx2|fma|avx512f|avx512_bf16|amx_bf16|amx_tile' /proc/cpuinfo 2>/dev/null | sort -u | tr '\n' ' ' || true)
[ -n "$isa" ] && cpu="$cpu (${isa% })"
cores=$(nproc)
python3 - "$work/reference.json" "$work/engine.json" "$size" "$steps" "$warmup" \
    "$cpu" "$cores" "$load_start" "$load_end" "$markdown" <<'PY'
import datetime, json, sys

ref_path, eng_path, size, steps, warmup, cpu, cores, load_start, load_end, md_path = sys.argv[1:]
ref = json.load(open(ref_path))
eng = json.load(open(eng_path))
modes = []
for r in eng["results"]:
    if r["mode"] not in modes:
        modes.append(r["mode"])
by = {("reference", r["batch"]): r for r in ref["results"]}
by.update({(r["mode"], r["batch"]): r for r in eng["results"]})
kernels = {r["mode"]: r["kernel"] for r in eng["results"]}
batches = sorted({b for (_, b) in by})

lines = [
    f"Measured {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC on {cpu}, {cores} logical CPUs; "
    f"load average (1/5/15 min) {load_start} at start, {load_end} at end.",
    f"Random {size} weights (seed 0), the same file for both programs; {steps} timed steps after "
    f"{warmup} warm-up per row; times are p50 / p90 / p99 ms per full agent step (nearest rank).",
    f"Reference: JAX {ref['jax_version']} jit on {ref['jax_backend']}, two full forward passes per step. "
    + "Engine kernels: " + ", ".join(f"{m} = {k}" for m, k in kernels.items()) + ".",
    "",
    "| batch | path | p50 ms | p90 ms | p99 ms | env-steps/s | GFLOP/s | speed-up vs reference (p50) |",
    "|---:|---|---:|---:|---:|---:|---:|---:|",
]
for b in batches:
    base = by.get(("reference", b))
    for m in ["reference"] + modes:
        r = by.get((m, b))
        if r is None:
            continue
        gf = r.get("gflops_per_s")
        gf = f"{gf:.0f}" if gf is not None else f"({r['nominal_gflops_per_s']:.0f} nominal)"
        ratio = f"{base['p50_ms'] / r['p50_ms']:.2f}x" if base else "n/a"
        lines.append(
            f"| {b} | {m} | {r['p50_ms']:.1f} | {r['p90_ms']:.1f} | {r['p99_ms']:.1f} | "
            f"{r['env_steps_per_s']:.2f} | {gf} | {ratio} |"
        )
text = "\n".join(lines)
print()
print(text)
if md_path:
    with open(md_path, "w") as f:
        f.write(text + "\n")
PY
