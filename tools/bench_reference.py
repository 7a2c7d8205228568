#!/usr/bin/env python3
"""Time the Python reference's per-step policy under ``jax.jit``: the baseline
that ``mgdt-bench`` is compared against (``tools/bench.sh`` runs both on the
same weights file).

Usage:
    python3 tools/bench_reference.py --weights W.safetensors [--batch 1,8,32]
        [--steps N] [--warmup K] [--seed S] [--json OUT]

One policy step is what the public MGDT notebook does per environment step,
as ONE jitted function over a batch of windows:

1. a full forward pass of ``tools/reference/mgdt_ref.py`` with every return 0;
2. timestep 0's return logits -> MGDT's expert target-return distribution
   ``softmax(log_softmax(0.75 * logits) + 10 * linspace(0, 1, R))`` -> a sample;
3. a second full forward pass with that return written into timestep 0
   (the released model reads only the first return token);
4. the last timestep's action logits -> keep those strictly above their 50th
   percentile -> softmax -> an action sample.

The weights are read from the engine's safetensors layout (tensor names
``module/param``, config in the ``mgdt.*`` metadata) into the reference's
nested ``params[module][name]`` and passed to the jitted function as
arguments (not baked in as constants). Computation is float32, JAX's default
threading (all cores). Between steps, on the host and untimed, each window
receives the sampled action, a pseudo-random reward and the next frame of a
fixed pseudo-random sequence, as ``mgdt-bench`` does. The timed span of a step
is the jitted call plus waiting for its result and copying the actions back.

Percentiles use the nearest-rank rule (as ``mgdt-bench``): with fewer than
100 steps p99 is the slowest step. Bad input: one message naming the flag,
exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent / "reference"))
import mgdt_ref  # noqa: E402  (made importable by the line above)

EXIT_USER_ERROR = 2
#: MGDT's return sampling (paper values) and the reference's action sampling.
RETURN_INV_TEMP = 0.75
KAPPA = 10.0
ACTION_INV_TEMP = 1.0
TOP_PERCENTILE = 50.0
#: Distinct pseudo-random frames cycled through (as mgdt-bench).
FRAME_POOL = 67


class UserError(Exception):
    """A problem with the user's input; shown without a traceback."""


def _batches(text: str) -> List[int]:
    out = []
    for part in text.split(","):
        try:
            b = int(part.strip())
        except ValueError:
            b = 0
        if b < 1:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated batch sizes >= 1 (e.g. 1,8,32), found {part!r} in {text!r}"
            )
        out.append(b)
    return out


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, found {text!r}")
    return n


def _non_negative(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, found {text!r}")
    return n


def load_weights(path: Path) -> "tuple[mgdt_ref.MgdtConfig, Dict[str, Dict[str, np.ndarray]]]":
    """The config and nested params of an engine weights file (``--weights``)."""
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise UserError(f"--weights {path}: expected a safetensors file, found no such file")
    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
            flat = {name: f.get_tensor(name) for name in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise UserError(f"--weights {path}: not a readable safetensors file ({e})") from None
    fields = {}
    for field in mgdt_ref.MgdtConfig.__dataclass_fields__:
        key = f"mgdt.{field}"
        if key not in meta:
            raise UserError(f"--weights {path}: metadata key {key} is missing (expected an mtro weights file)")
        value = meta[key]
        if value in ("true", "false"):
            fields[field] = value == "true"
        else:
            try:
                fields[field] = int(value)
            except ValueError:
                raise UserError(f"--weights {path}: metadata {key} should be an integer, found {value!r}") from None
    try:
        config = mgdt_ref.MgdtConfig(**fields)
    except ValueError as e:
        raise UserError(f"--weights {path}: {e}") from None
    params: Dict[str, Dict[str, np.ndarray]] = {}
    for name, arr in flat.items():
        module, _, leaf = name.rpartition("/")
        params.setdefault(module, {})[leaf] = np.asarray(arr, dtype=np.float32)
    for module, names in mgdt_ref.param_shapes(config).items():
        for leaf, shape in names.items():
            got = params.get(module, {}).get(leaf)
            if got is None:
                raise UserError(f"--weights {path}: tensor {module}/{leaf} {list(shape)} is missing")
            if tuple(got.shape) != tuple(shape):
                raise UserError(
                    f"--weights {path}: tensor {module}/{leaf}: expected shape {list(shape)}, found {list(got.shape)}"
                )
    return config, params


def make_step(config: mgdt_ref.MgdtConfig):
    """The jitted policy step: (params, key, obs, actions, rewards) -> (actions, returns)."""
    import jax
    import jax.numpy as jnp

    prior = KAPPA * jnp.linspace(0.0, 1.0, config.num_returns, dtype=jnp.float32)

    def step(params, key, observations, actions, rewards):
        b, t = actions.shape
        k_ret, k_act = jax.random.split(key)
        zeros = jnp.zeros((b, t), dtype=jnp.int32)
        ret_logits, _, _ = mgdt_ref.forward(
            params, config, observations, zeros, actions, rewards, xp=jnp, dtype=jnp.float32
        )
        logp = jax.nn.log_softmax(RETURN_INV_TEMP * ret_logits[:, 0, :], axis=-1) + prior
        ret_class = jax.random.categorical(k_ret, logp, axis=-1)
        target = (ret_class + config.return_min).astype(jnp.int32)
        n = 1 if config.single_return_token else t
        returns = zeros.at[:, :n].set(target[:, None])
        _, act_logits, _ = mgdt_ref.forward(
            params, config, observations, returns, actions, rewards, xp=jnp, dtype=jnp.float32
        )
        z = act_logits[:, -1, :]
        threshold = jnp.percentile(z, TOP_PERCENTILE, axis=-1, keepdims=True)
        masked = jnp.where(z > threshold, ACTION_INV_TEMP * z, -jnp.inf)
        action = jax.random.categorical(k_act, masked, axis=-1)
        return action.astype(jnp.int32), target

    return jax.jit(step)


def percentile(sorted_ms: List[float], q: float) -> float:
    """Nearest-rank percentile of sorted samples."""
    rank = math.ceil(q / 100.0 * len(sorted_ms))
    return sorted_ms[min(max(rank, 1), len(sorted_ms)) - 1]


def nominal_gflop(config: mgdt_ref.MgdtConfig, batch: int) -> float:
    """FLOPs of two full forward passes over every token (what the reference
    asks for; XLA may skip some), weight matmuls and attention, in GFLOP."""
    d, a, m = config.d_model, config.num_heads * config.key_size, config.mlp_hidden
    n, h, k = config.seq_len, config.num_heads, config.key_size
    patch_in = config.patch_size * config.patch_size * config.image_channels
    frames = config.window
    per_pass = 2 * frames * config.num_patches * patch_in * d
    per_pass += config.num_layers * (n * 2 * (3 * d * a + a * d + 2 * d * m) + 4 * h * n * n * k)
    heads = config.num_returns + config.num_actions + (config.num_rewards if config.predict_reward else 0)
    per_pass += 2 * frames * d * heads
    return 2 * per_pass * batch / 1e9


def time_batch(step, params, config, batch: int, warmup: int, steps: int, seed: int) -> Dict[str, Any]:
    """Times `steps` policy steps on `batch` moving windows after `warmup` untimed ones."""
    import jax

    rng = np.random.default_rng(seed)
    h, w, c, t = config.image_height, config.image_width, config.image_channels, config.window
    pool = rng.integers(0, 256, size=(FRAME_POOL, h, w, c), dtype=np.uint8)
    obs = np.zeros((batch, t, h, w, c), dtype=np.uint8)
    obs[:, -1] = pool[np.arange(batch) % FRAME_POOL]
    actions = np.zeros((batch, t), dtype=np.int32)
    rewards = np.zeros((batch, t), dtype=np.float32)
    key = jax.random.PRNGKey(seed)

    compile_start = time.perf_counter()
    jax.block_until_ready(step(params, key, obs, actions, rewards))
    compile_s = time.perf_counter() - compile_start

    ms: List[float] = []
    for s in range(warmup + steps):
        key, sub = jax.random.split(key)
        start = time.perf_counter()
        act, _target = step(params, sub, obs, actions, rewards)
        act = np.asarray(act)  # waits for the result
        elapsed = (time.perf_counter() - start) * 1e3
        if s >= warmup:
            ms.append(elapsed)
        # The window moves: record the action and reward, then the next frame.
        actions[:, -1] = act
        rewards[:, -1] = (rng.integers(0, 16, size=batch) == 0).astype(np.float32)
        obs[:, :-1] = obs[:, 1:]
        actions[:, :-1] = actions[:, 1:]
        rewards[:, :-1] = rewards[:, 1:]
        obs[:, -1] = pool[(s * batch + np.arange(batch) + batch + 1) % FRAME_POOL]
        actions[:, -1] = 0
        rewards[:, -1] = 0.0
    srt = sorted(ms)
    mean = sum(ms) / len(ms)
    gflop = nominal_gflop(config, batch)
    return {
        "mode": "reference",
        "kernel": f"jax-{jax.__version__}-jit-{jax.default_backend()}",
        "batch": batch,
        "steps": steps,
        "warmup": warmup,
        "p50_ms": percentile(srt, 50),
        "p90_ms": percentile(srt, 90),
        "p99_ms": percentile(srt, 99),
        "mean_ms": mean,
        "min_ms": srt[0],
        "max_ms": srt[-1],
        "env_steps_per_s": batch / (mean / 1e3),
        "nominal_gflop_per_step": gflop,
        "nominal_gflops_per_s": gflop / (mean / 1e3),
        "compile_s": compile_s,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "step_ms": ms,
    }


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", required=True, type=Path, help="engine weights (safetensors)")
    parser.add_argument("--batch", type=_batches, default=[1], help="batch sizes, comma-separated (default 1)")
    parser.add_argument("--steps", type=_positive, default=10, help="timed steps per batch size (default 10)")
    parser.add_argument("--warmup", type=_non_negative, default=2, help="untimed steps after compiling (default 2)")
    parser.add_argument("--seed", type=_non_negative, default=0, help="seed of frames, rewards and draws")
    parser.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    try:
        if args.json is not None and not (args.json.parent if str(args.json.parent) else Path(".")).is_dir():
            raise UserError(f"--json {args.json}: expected an existing directory to write into")
        try:
            import jax
        except ImportError:
            raise UserError(
                "JAX is not installed: pip install -r tools/requirements-bench.txt (or tools/setup.sh --bench)"
            ) from None
        config, np_params = load_weights(args.weights)
        params = jax.tree_util.tree_map(jax.numpy.asarray, np_params)
        del np_params
        step = make_step(config)
        load = os.getloadavg() if hasattr(os, "getloadavg") else None
        print(
            f"bench_reference: {args.weights} (d_model {config.d_model}, {config.num_layers} layers), "
            f"JAX {jax.__version__} on {jax.default_backend()} ({jax.devices()[0]}), "
            f"{args.steps} timed steps after {args.warmup} warm-up"
        )
        print(f"machine: {cpu_model()} ({os.cpu_count()} logical CPUs), load average at start {load}")
        print(f"{'mode':<10} {'batch':>5} {'p50 ms':>9} {'p90 ms':>9} {'p99 ms':>9} {'env-steps/s':>12} {'compile s':>10}")
        results = []
        for b in args.batch:
            r = time_batch(step, params, config, b, args.warmup, args.steps, args.seed)
            results.append(r)
            print(
                f"{'reference':<10} {b:>5} {r['p50_ms']:>9.2f} {r['p90_ms']:>9.2f} {r['p99_ms']:>9.2f} "
                f"{r['env_steps_per_s']:>12.2f} {r['compile_s']:>10.1f}",
                flush=True,
            )
        if args.json is not None:
            doc = {
                "tool": "bench_reference.py",
                "jax_version": jax.__version__,
                "jax_backend": jax.default_backend(),
                "machine": {"cpu_model": cpu_model(), "logical_cpus": os.cpu_count(), "load_average": load},
                "model": {"source": str(args.weights), "config": dataclasses.asdict(config)},
                "seed": args.seed,
                "results": results,
            }
            tmp = args.json.with_name(f".{args.json.name}.tmp-{os.getpid()}")
            tmp.write_text(json.dumps(doc, indent=2))
            tmp.replace(args.json)
    except UserError as e:
        print(f"bench_reference.py: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
