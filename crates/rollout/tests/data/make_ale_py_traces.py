"""Writes ale-py-traces.tsv: what ale-py (a separately built, newer ALE) shows
for a fixed random action sequence in every game of the project's table. The
emulator test (tests/ale_py.rs) replays the same sequence on the ALE 0.6
that the rollout crate builds and compares frame for frame.

Run with `python3 make_ale_py_traces.py [--out FILE]` (needs the ale-py and
numpy of tools/requirements.txt); tools/tests/test_ale_traces.py checks that
the committed file is what this script writes.

One trace, per game:
- the ROM `<rom>.bin` from ale-py's ROM folder, `random_seed` SEED,
  `repeat_action_probability` 0;
- FRAMES single emulator frames (no frame skip); before frame k the LCG
  x <- x * 6364136223846793005 + 1442695040888963407 (mod 2^64), starting at
  ACTION_SEED, picks minimal[(x >> 33) % len(minimal)], where `minimal` is the
  emulator's minimal action set; after a game over the game is reset and the
  sequence goes on;
- after every frame: the grayscale screen's hash
  h = sum_i screen[i] * (2654435761 * i + 1) (mod 2^64, row-major), and the
  digest d <- (((d * 31 + h) * 31 + 7 * reward) * 31 + 13 * lives) * 31 + over
  (mod 2^64, over = 1 at a game over), starting at d = 0 with the reset
  screen's hash folded in the same way with reward, lives and over 0;
- the digest after every CHECKPOINT frames, so a difference is located to a
  window.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from ale_py import ALEInterface, LoggerMode, roms, __version__ as ALE_PY_VERSION

HERE = Path(__file__).resolve().parent
TABLE = HERE.parent.parent / "data" / "atari-scores.tsv"
OUT = HERE / "ale-py-traces.tsv"

SEED = 1
ACTION_SEED = 12345
FRAMES = 2000
CHECKPOINT = 250
MASK = (1 << 64) - 1
_WEIGHTS = np.arange(256 * 256, dtype=np.uint64) * np.uint64(2654435761) + np.uint64(1)


def screen_hash(screen: np.ndarray) -> int:
    """The screen hash of the module docstring (numpy's uint64 wraps mod 2^64)."""
    flat = screen.reshape(-1).astype(np.uint64)
    return int((flat * _WEIGHTS[: flat.size]).sum(dtype=np.uint64))


def fold(digest: int, h: int, reward: int, lives: int, over: bool) -> int:
    """One frame folded into the digest."""
    for v in (h, 7 * reward, 13 * lives, int(over)):
        digest = (digest * 31 + v) & MASK
    return digest


def rom_stems(table: Path = TABLE) -> list[str]:
    """The ROM stems of the project's game table, in its order."""
    stems = []
    for line in table.read_text().splitlines():
        if line and not line.startswith("#"):
            stems.append(line.split("\t")[1])
    return stems


def trace(stem: str, frames: int = FRAMES) -> dict:
    """One game's trace (see the module docstring)."""
    ale = ALEInterface()
    ale.setInt("random_seed", SEED)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path(stem))
    legal = ale.getLegalActionSet()
    minimal = [a.value for a in ale.getMinimalActionSet()]
    digest = fold(0, screen_hash(ale.getScreenGrayscale()), 0, 0, False)
    x, total, overs, checkpoints = ACTION_SEED, 0, 0, []
    for k in range(frames):
        x = (x * 6364136223846793005 + 1442695040888963407) & MASK
        action = minimal[(x >> 33) % len(minimal)]
        reward = int(ale.act(legal[action]))
        total += reward
        over = ale.game_over()
        digest = fold(digest, screen_hash(ale.getScreenGrayscale()), reward, ale.lives(), over)
        if over:
            overs += 1
            ale.reset_game()
        if (k + 1) % CHECKPOINT == 0:
            checkpoints.append(digest)
    return {"rom": stem, "minimal": minimal, "reward": total, "game_overs": overs,
            "checkpoints": checkpoints}


def render(traces: list[dict]) -> str:
    """The fixture file's text."""
    lines = [
        f"# ale-py {ALE_PY_VERSION} traces, written by make_ale_py_traces.py (its docstring defines them):",
        f"# seed {SEED}, repeat_action_probability 0, {FRAMES} frames, action LCG from {ACTION_SEED},",
        f"# digest after every {CHECKPOINT} frames (hex). Columns: rom, minimal action set,",
        "# summed reward, game overs, digests.",
    ]
    for t in traces:
        lines.append("\t".join([
            t["rom"], ",".join(map(str, t["minimal"])), str(t["reward"]), str(t["game_overs"]),
            ",".join(f"{d:016x}" for d in t["checkpoints"]),
        ]))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"output file (default {OUT})")
    args = parser.parse_args(argv)
    ALEInterface.setLoggerMode(LoggerMode.Error)
    text = render([trace(stem) for stem in rom_stems()])
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
