#!/usr/bin/env python3
"""Regenerate the committed model fixtures under ``tests/fixtures/``.

Usage: python3 tools/reference/make_fixtures.py [--out-dir tests/fixtures]

For each fixture model (``tiny``: the released layout at a small size;
``tiny-alt``: a differently shaped model so nothing can be tied to the released
sizes; ``tiny-noreward``: a model trained without ``predict_reward``, so no
reward embedding, reward head or reward token) it writes, deterministically
(fixed seeds):

- ``checkpoint.pkl``: a random model pickled like the official checkpoint,
  ``(params, {})`` with nested dicts of float32 NumPy arrays;
- ``model.safetensors``: the output of ``tools/convert_checkpoint.py`` for it;
- ``cases.safetensors``: a batch of input windows and the reference's expected
  logits (computed in float64 by ``mgdt_ref.forward``, stored as float32);
- ``policy.safetensors``: the reference's action and target-return
  distributions for those logits (see ``policy_cases.py``);
- ``README.md``: what each case row is.

The Rust engine (f32) is compared against ``cases.safetensors`` with a
tolerance of 1e-4.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import mgdt_ref  # noqa: E402
import policy_cases  # noqa: E402
from mgdt_ref import MgdtConfig  # noqa: E402

REPO = HERE.parent.parent
CONVERTER = REPO / "tools" / "convert_checkpoint.py"

#: Pickle protocol of the official checkpoint era (Python 3.8-3.13 default).
PICKLE_PROTOCOL = 4


@dataclasses.dataclass(frozen=True)
class Fixture:
    """One fixture model: its folder name, config, seeds and converter flags."""

    name: str
    config: MgdtConfig
    param_seed: int
    case_seed: int
    converter_flags: Tuple[str, ...]
    summary: str


FIXTURES = (
    Fixture(
        name="tiny",
        config=MgdtConfig(d_model=128, num_layers=2, num_heads=2, key_size=64, patch_size=14, window=4),
        param_seed=20240601,
        case_seed=7,
        converter_flags=(),
        summary=(
            "the released layout at a small size: d_model 128, 2 layers, 2 heads of 64, patch 14 "
            "(36 patches), window 4, 18 actions, 4 rewards, 120 returns from -20, "
            "single_return_token true, predict_reward true"
        ),
    ),
    Fixture(
        name="tiny-alt",
        config=MgdtConfig(
            d_model=96, num_layers=3, num_heads=3, key_size=32, patch_size=12, window=3,
            num_returns=60, return_min=-10, single_return_token=False, predict_reward=True,
        ),
        param_seed=20240602,
        case_seed=8,
        converter_flags=(
            "--key-size", "32", "--override-head-rule", "--return-min", "-10", "--no-single-return-token",
        ),
        summary=(
            "a differently shaped model: d_model 96, 3 layers, 3 heads of 32, patch 12 (7x7 = 49 "
            "patches), window 3, 18 actions, 4 rewards, 60 returns from -10, "
            "single_return_token FALSE (every return token is attended), predict_reward true"
        ),
    ),
    Fixture(
        name="tiny-noreward",
        config=MgdtConfig(d_model=64, num_layers=2, num_heads=1, key_size=64, patch_size=14, window=4,
                          predict_reward=False),
        param_seed=20240603,
        case_seed=9,
        converter_flags=(),
        summary=(
            "a model without a reward head: d_model 64, 2 layers, 1 head of 64, patch 14 (36 patches), "
            "window 4, 18 actions, 120 returns from -20, single_return_token true, predict_reward FALSE "
            "(no reward embedding embed_2, no reward head rew_linear, 38 tokens per timestep: rewards "
            "are inputs that no logit depends on)"
        ),
    ),
)


# ---------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------


def noise_frame(rng: np.random.Generator, cfg: MgdtConfig) -> np.ndarray:
    """Uniform random bytes: every patch and every pixel position matters."""
    return rng.integers(0, 256, size=(cfg.image_height, cfg.image_width, cfg.image_channels), dtype=np.uint8)


def atari_frame(rng: np.random.Generator, cfg: MgdtConfig) -> np.ndarray:
    """Mostly black with a few bright rectangles, like a preprocessed Atari screen."""
    f = np.zeros((cfg.image_height, cfg.image_width, cfg.image_channels), dtype=np.uint8)
    # A dim band like a playfield floor, then objects of varied size and brightness.
    f[cfg.image_height - 6 : cfg.image_height - 4, :, :] = 40
    for _ in range(int(rng.integers(3, 6))):
        h, w = int(rng.integers(2, 12)), int(rng.integers(2, 16))
        y, x = int(rng.integers(0, cfg.image_height - h)), int(rng.integers(0, cfg.image_width - w))
        f[y : y + h, x : x + w, :] = int(rng.integers(90, 256))
    return f


def zero_frame(cfg: MgdtConfig) -> np.ndarray:
    """The all-zero frame of a padding timestep."""
    return np.zeros((cfg.image_height, cfg.image_width, cfg.image_channels), dtype=np.uint8)


# ---------------------------------------------------------------------------
# Cases
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class Case:
    """One batch row: a full window of inputs and what it exercises."""

    description: str
    frames: List[np.ndarray]
    frame_kinds: List[str]
    returns: List[int]
    actions: List[int]
    rewards: List[float]


def build_cases(cfg: MgdtConfig, seed: int) -> List[Case]:
    """The batch rows, generic in the config (window, return range)."""
    rng = np.random.default_rng(seed)
    w = cfg.window
    lo, hi = cfg.return_min, cfg.return_max  # hi's own token is past the table
    mid = lo + (cfg.num_returns * 2) // 3

    def frames(kinds: List[str]) -> List[np.ndarray]:
        out = []
        for kind in kinds:
            if kind == "noise":
                out.append(noise_frame(rng, cfg))
            elif kind == "atari":
                out.append(atari_frame(rng, cfg))
            else:
                out.append(zero_frame(cfg))
        return out

    cases: List[Case] = []
    start_kinds = ["zero"] * (w - 1) + ["atari"]
    start_frames = frames(start_kinds)
    zeros_i = [0] * w
    zeros_f = [0.0] * w
    cases.append(Case(
        "episode start, first pass: window-1 all-zero padding timesteps (action 0, reward 0) then the "
        "first frame; all returns 0 (the pass that reads the return logits)",
        start_frames, start_kinds, list(zeros_i), list(zeros_i), list(zeros_f)))
    cases.append(Case(
        f"episode start, second pass: same window with the sampled target return {mid} in timestep 0 "
        "(the pass that reads the last timestep's action logits)",
        start_frames, start_kinds, [mid] + zeros_i[1:], list(zeros_i), list(zeros_f)))

    def row(kinds, rets, acts, rews):
        return kinds[:w], rets[:w], acts[:w], rews[:w]

    # Rows 2-4 differ only in timestep 0's return, all three clamp to the table's last row.
    kinds, rets, acts, rews = row(["noise"] * 4, [hi - 1, hi + 150, lo - 15, lo + 57],
                                  [1, 2, 3, 4], [1.0, 0.0, -1.0, 0.5])
    noise_a = frames(kinds)
    for r0, what in ((hi - 1, f"exactly {hi - 1} (the table's last row)"),
                     (hi, f"exactly {hi}: clamps to the last row, must equal row 2"),
                     (hi + 150, f"{hi + 150}, above the clip: must equal row 2")):
        cases.append(Case(
            f"random-noise frames; timestep-0 return {what}; later returns {rets[1:]} "
            "(above/below the clip range)",
            noise_a, kinds, [r0] + rets[1:], acts, rews))

    # Rows 5-6 differ only in timestep 0's return, both clamp to the table's first row.
    kinds, rets, acts, rews = row(["atari"] * 4, [lo, lo + 1, 0, hi], [5, 6, 7, 8], [-3.0, 2.0, 0.0, 100.0])
    atari_a = frames(kinds)
    for r0, what in ((lo, f"exactly {lo} (the table's first row)"),
                     (lo - 15, f"{lo - 15}, below the clip: must equal row 5")):
        cases.append(Case(
            f"Atari-like frames (black, a few bright rectangles); timestep-0 return {what}; "
            "integer rewards -3, 2, 0, 100",
            atari_a, kinds, [r0] + rets[1:], acts, rews))

    kinds, rets, acts, rews = row(["noise"] * 4, [lo + 1, hi - 1, hi, lo - 15], [9, 10, 11, 12],
                                  [0.5, -0.25, 7.0, 0.0])
    cases.append(Case(
        f"random-noise frames; returns {rets} (just inside the low end, the top row, the clamped top, "
        "below the clip); fractional rewards 0.5 and -0.25",
        frames(kinds), kinds, rets, acts, rews))

    kinds, rets, acts, rews = row(["atari", "noise", "zero", "atari"], [mid - 20, 3, -1, lo - 1],
                                  [13, 14, 15, 16], [-0.001, 3.0, -3.0, 0.0])
    cases.append(Case(
        "mixed frames (Atari-like, noise, all-zero, Atari-like) inside one window; rewards "
        "-0.001 (tiny negative), +3, -3, 0",
        frames(kinds), kinds, rets, acts, rews))

    kinds, rets, acts, rews = row(["atari"] * 4, [0, -5, mid, 13], [17, 0, 4, 8], [0.0, -0.0, 1.0, -1.0])
    cases.append(Case(
        "Atari-like frames; returns around 0; rewards 0, -0.0 (class 0 like +0), +1, -1",
        frames(kinds), kinds, rets, acts, rews))

    kinds, rets, acts, rews = row(["noise", "atari", "noise", "atari"], [hi - 30, lo + 5, hi + 1, 1],
                                  [16, 12, 8, 17], [250.0, -0.5, 0.0, 4.0])
    cases.append(Case(
        "alternating noise / Atari-like frames; large reward 250; covers the remaining actions",
        frames(kinds), kinds, rets, acts, rews))
    return cases


def stack_cases(cases: List[Case]) -> Dict[str, np.ndarray]:
    """The model inputs of all rows, in the tensor names and dtypes of ``mgdt-forward``."""
    return {
        "observations": np.stack([np.stack(c.frames) for c in cases]).astype(np.uint8),
        "returns": np.array([c.returns for c in cases], dtype=np.int32),
        "actions": np.array([c.actions for c in cases], dtype=np.int32),
        "rewards": np.array([c.rewards for c in cases], dtype=np.float32),
    }


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------


def write_checkpoint(params: Dict[str, Dict[str, np.ndarray]], path: Path) -> None:
    """Pickle ``(params, {})`` the way the official checkpoint is stored."""
    ordered = {module: {name: params[module][name] for name in sorted(params[module])} for module in sorted(params)}
    path.write_bytes(pickle.dumps((ordered, {}), protocol=PICKLE_PROTOCOL))


def run_converter(fixture: Fixture, pkl: Path, out: Path) -> None:
    """Convert with the real command-line tool, as a user would."""
    cmd = [sys.executable, str(CONVERTER), str(pkl), str(out), *fixture.converter_flags]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"make_fixtures: converter failed for {fixture.name}:\n{done.stderr}")


def readme(fixture: Fixture, cases: List[Case], inputs: Dict[str, np.ndarray]) -> str:
    """The fixture folder's README: model, files, and one line per case row."""
    cfg = fixture.config
    ret_tok = mgdt_ref.return_tokens(inputs["returns"], cfg)
    rew_tok = mgdt_ref.reward_tokens(inputs["rewards"])
    lines = [
        f"# Fixture `{fixture.name}`",
        "",
        "Generated by `python3 tools/reference/make_fixtures.py`; do not edit by hand "
        "(the pytest suite checks that regenerating reproduces these files).",
        "",
        f"Model: {fixture.summary}. Random weights (seed {fixture.param_seed}, `mgdt_ref.init_params`).",
        "",
        "Files:",
        "- `checkpoint.pkl`: the model pickled like the official checkpoint, `(params, {})`, "
        "nested dicts of float32 NumPy arrays with the official module/parameter names.",
        "- `model.safetensors`: `python3 tools/convert_checkpoint.py checkpoint.pkl model.safetensors"
        + (" " + " ".join(fixture.converter_flags) if fixture.converter_flags else "") + "`.",
        "- `cases.safetensors`: inputs `observations` u8 [B,T,84,84,1], `returns` i32 [B,T], "
        "`actions` i32 [B,T], `rewards` f32 [B,T], and the reference's expected `return_logits` "
        f"f32 [B,T,{cfg.num_returns}], `action_logits` f32 [B,T,{cfg.num_actions}]"
        + (f", `reward_logits` f32 [B,T,{cfg.num_rewards}]" if cfg.predict_reward else " (no reward head)")
        + ", computed in float64 by `tools/reference/mgdt_ref.py` then cast. "
        f"B = {len(cases)}, T = {cfg.window}. Compare f32 engines with max abs difference <= 1e-4.",
        "- `policy.safetensors`: the reference's sampling distributions (float64) for float32 logit rows: "
        f"`action_logits` [{len(cases) + 5}, {cfg.num_actions}] (each case row's last-timestep action logits, "
        "then 5 hand-made rows: ramp, reversed ramp, ties at the median, spread, mixed) -> `action_probs` "
        "(inverse temperature 1.0, keep logits strictly above the 50th percentile, softmax); "
        f"`return_logits` [{len(cases)}, {cfg.num_returns}] (each case row's timestep-0 return logits) -> "
        "`return_probs_kappa10` / `return_probs_kappa0` (softmax(log_softmax(0.75 * logits) + "
        "kappa * linspace(0, 1, R)) with kappa 10 (paper) and 0 (notebook)).",
        "",
        f"Return tokens are clip(R, {cfg.return_min}, {cfg.return_max}) - ({cfg.return_min}), clamped to "
        f"{cfg.num_returns - 1}; reward classes are by sign (r > 0 -> 1, r < 0 -> 3, else 0)."
        + (" With single_return_token only timestep 0's return affects any logit." if cfg.single_return_token
           else " single_return_token is false: every timestep's return affects later logits."),
        "",
        "| row | case | frames | returns (tokens) | actions | rewards (classes) |",
        "|---|---|---|---|---|---|",
    ]
    for i, c in enumerate(cases):
        rets = ", ".join(f"{r} ({t})" for r, t in zip(c.returns, ret_tok[i]))
        rews = ", ".join(f"{r:g} ({t})" for r, t in zip(c.rewards, rew_tok[i]))
        lines.append(
            f"| {i} | {c.description} | {', '.join(c.frame_kinds)} | {rets} | "
            f"{', '.join(map(str, c.actions))} | {rews} |"
        )
    lines.append("")
    return "\n".join(lines)


def make_fixture(fixture: Fixture, out_root: Path) -> None:
    """Write the four files of one fixture under ``out_root / fixture.name``."""
    from safetensors.numpy import load_file, save_file

    cfg = fixture.config
    out = out_root / fixture.name
    out.mkdir(parents=True, exist_ok=True)
    params = mgdt_ref.init_params(cfg, fixture.param_seed)
    pkl = out / "checkpoint.pkl"
    write_checkpoint(params, pkl)
    model = out / "model.safetensors"
    run_converter(fixture, pkl, model)
    converted = load_file(str(model))
    for module, names in params.items():
        for name, arr in names.items():
            if not np.array_equal(converted[f"{module}/{name}"], arr):
                raise SystemExit(f"make_fixtures: converted tensor {module}/{name} differs from the checkpoint")

    cases = build_cases(cfg, fixture.case_seed)
    inputs = stack_cases(cases)
    ret, act, rew = mgdt_ref.forward(
        params, cfg, inputs["observations"], inputs["returns"], inputs["actions"], inputs["rewards"]
    )
    tensors = dict(inputs)
    tensors["return_logits"] = ret.astype(np.float32)
    tensors["action_logits"] = act.astype(np.float32)
    if rew is not None:
        tensors["reward_logits"] = rew.astype(np.float32)
    meta = {
        "fixture": fixture.name,
        "model": fixture.summary,
        "tolerance": "1e-4 max abs difference for f32 engines",
    }
    for i, c in enumerate(cases):
        meta[f"case.{i}"] = c.description
    save_file(tensors, str(out / "cases.safetensors"), metadata=meta)
    (out / "cases.safetensors").chmod(0o644)  # safetensors writes owner-only files
    policy = policy_cases.policy_tensors(tensors["return_logits"], tensors["action_logits"])
    save_file(policy, str(out / "policy.safetensors"), metadata={
        "fixture": fixture.name,
        "action": f"inv_temp {policy_cases.ACTION_INV_TEMP}, top_percentile {policy_cases.ACTION_TOP_PERCENTILE}",
        "return": f"inv_temp {policy_cases.RETURN_INV_TEMP}, kappa 10 and 0",
    })
    (out / "policy.safetensors").chmod(0o644)
    (out / "README.md").write_text(readme(fixture, cases, inputs))


def main() -> int:
    """Regenerate every fixture."""
    parser = argparse.ArgumentParser(description="Regenerate the MGDT fixtures deterministically.")
    parser.add_argument("--out-dir", type=Path, default=REPO / "tests" / "fixtures",
                        help="folder that receives one subfolder per fixture (default tests/fixtures)")
    args = parser.parse_args()
    for fixture in FIXTURES:
        make_fixture(fixture, args.out_dir)
        print(f"make_fixtures: wrote {args.out_dir / fixture.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
