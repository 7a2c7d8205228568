"""Writes terminal-frames.tsv: dopamine's own Atari preprocessing, driven by
ale-py, on episodes that end at each position of a frame-skip step. The
environment test (tests/terminal_frame.rs) plays the same episodes with the
rollout crate's AtariEnv (ALE 0.6, JPEG off) and compares every model frame.

Run with

    python3 make_terminal_frames.py NEW/atari_lib.py OLD/atari_lib.py [--out FILE]

where NEW is dopamine-rl 4.1.2's `dopamine/discrete_domains/atari_lib.py`
and OLD is dopamine-rl 4.0.2's (`pip download dopamine-rl==4.1.2 --no-deps`,
unzip the wheel; the same for 4.0.2). The Python environment needs ale-py
0.12.1 and numpy (tools/requirements.txt), opencv-python-headless (dopamine
resizes with cv2.INTER_AREA) and gin-config (dopamine's decorator); it never
imports dopamine's package, whose module also loads TensorFlow: the class
`AtariPreprocessing` is taken from each file's source as it stands and run
unchanged.

Dopamine-rl up to 4.0.2 stops a frame-skip step at game over before reading
the screen; 4.0.5 and later read the screen of the last two frames first and
then stop, which changes the pooled frame of a step that ends on its frame 3
or 4. Both are run; the crate must equal the new one.

One episode per case (game, action seed): the ROM from ale-py's folder,
`random_seed` 1, `repeat_action_probability` 0 (the ALE 0.6 of the crate
agrees with ale-py frame for frame on these games at seed 1: tests/ale_py.rs),
frame skip 4, no terminal on life loss, screen 84 x 84. Before each agent
step the LCG x <- x * 6364136223846793005 + 1442695040888963407 (mod 2^64),
starting at the action seed, picks minimal[(x >> 33) % len(minimal)]; the
episode runs to game over. Every model frame (reset's first) is hashed as
h = sum_i frame[i] * (2654435761 * i + 1) (mod 2^64), and the digest
d <- (d * 31 + h) * 31 + reward (mod 2^64) folds each step's frame and reward,
starting from the reset frame's hash.

Columns: rom, action seed, steps, the frame of the last step on which the
game ended (1..4), summed reward, the digest of the episode with the new
order, the hash of the final frame with the new order and with the old one.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import sys
from pathlib import Path

import numpy as np
from ale_py import ALEInterface, LoggerMode, __version__ as ALE_PY_VERSION, roms

HERE = Path(__file__).resolve().parent
OUT = HERE / "terminal-frames.tsv"

SEED = 1
MASK = (1 << 64) - 1
MAX_STEPS = 5000
#: (ROM, action seed): episodes that end on frame 1, 2, 3 and 4 of a step.
CASES = [
    ("breakout", 1),
    ("berzerk", 2),
    ("qbert", 2),
    ("air_raid", 1),
    ("jamesbond", 2),
    ("carnival", 3),
]
_WEIGHTS = np.arange(256 * 256, dtype=np.uint64) * np.uint64(2654435761) + np.uint64(1)


def frame_hash(frame: np.ndarray) -> int:
    """The frame hash of the module docstring (numpy's uint64 wraps mod 2^64)."""
    flat = np.ascontiguousarray(frame).reshape(-1).astype(np.uint64)
    return int((flat * _WEIGHTS[: flat.size]).sum(dtype=np.uint64))


def preprocessing_class(atari_lib: Path):
    """dopamine's AtariPreprocessing, from the source of `atari_lib`, unchanged."""
    import cv2  # opencv-python-headless: only the generator needs it
    import gin  # gin-config: dopamine's @gin.configurable

    tree = ast.parse(atari_lib.read_text(), filename=str(atari_lib))
    nodes = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "AtariPreprocessing"]
    if len(nodes) != 1:
        raise SystemExit(f"{atari_lib}: expected one class AtariPreprocessing, found {len(nodes)}")
    # A module name per file, so gin registers the two classes apart.
    module = "atari_lib_" + str(abs(hash(str(atari_lib.resolve()))))
    namespace = {"np": np, "cv2": cv2, "gin": gin, "Box": None, "__name__": module}
    exec(compile(ast.Module(body=nodes, type_ignores=[]), str(atari_lib), "exec"), namespace)
    return namespace["AtariPreprocessing"]


class AleGymEnv:
    """What dopamine's preprocessing asks of its gym environment, on ale-py
    directly: frame skip 1, the legacy gym step tuple, the emulator as both
    `.ale` (dopamine <= 4.0.x) and `.env.ale` (4.1.x)."""

    def __init__(self, stem: str):
        self.ale = ALEInterface()
        self.ale.setInt("random_seed", SEED)
        self.ale.setFloat("repeat_action_probability", 0.0)
        self.ale.loadROM(roms.get_rom_path(stem))
        self.env = self
        self.legal = self.ale.getLegalActionSet()
        self.minimal = [a.value for a in self.ale.getMinimalActionSet()]
        h, w = self.ale.getScreenDims()

        class Space:
            shape = (h, w, 1)

        self.observation_space = Space()

    def reset(self):
        self.ale.reset_game()
        self.frames = 0

    def step(self, action: int):
        self.frames += 1
        reward = self.ale.act(self.legal[action])
        return None, reward, self.ale.game_over(), {}


def episode(preprocessing, stem: str, action_seed: int) -> dict:
    env = AleGymEnv(stem)
    legacy = "use_legacy_gym" in inspect.signature(preprocessing.__init__).parameters
    kwargs = {"use_legacy_gym": True} if legacy else {}
    pre = preprocessing(env, frame_skip=4, terminal_on_life_loss=False, screen_size=84, **kwargs)
    frame = pre.reset()
    digest = frame_hash(frame)
    x, total, steps = action_seed, 0, 0
    while True:
        x = (x * 6364136223846793005 + 1442695040888963407) & MASK
        action = env.minimal[(x >> 33) % len(env.minimal)]
        frame, reward, terminal, _ = pre.step(action)
        steps += 1
        total += int(reward)
        digest = (((digest * 31 + frame_hash(frame)) & MASK) * 31 + int(reward)) & MASK
        if terminal:
            break
        if steps >= MAX_STEPS:
            raise SystemExit(f"{stem} seed {action_seed}: no game over in {MAX_STEPS} steps")
    return {"steps": steps, "last_frame": env.frames - 4 * (steps - 1), "reward": total, "digest": digest,
            "final": frame_hash(frame)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("new", type=Path, help="dopamine-rl 4.1.2's dopamine/discrete_domains/atari_lib.py")
    parser.add_argument("old", type=Path, help="dopamine-rl 4.0.2's dopamine/discrete_domains/atari_lib.py")
    parser.add_argument("--out", type=Path, default=OUT, help=f"output file (default {OUT})")
    args = parser.parse_args(argv)
    ALEInterface.setLoggerMode(LoggerMode.Error)
    new, old = preprocessing_class(args.new), preprocessing_class(args.old)
    import cv2

    lines = [
        f"# dopamine AtariPreprocessing on ale-py {ALE_PY_VERSION} (cv2 {cv2.__version__}), written by",
        "# make_terminal_frames.py (its docstring defines the columns): seed 1, frame skip 4, LCG actions.",
        "# rom, action seed, steps, last step's game-over frame (1..4), reward, digest (new order),",
        "# final frame hash (dopamine >= 4.0.5: read, then stop), final frame hash (<= 4.0.2: stop first).",
    ]
    for stem, action_seed in CASES:
        a, b = episode(new, stem, action_seed), episode(old, stem, action_seed)
        assert (a["steps"], a["reward"], a["last_frame"]) == (b["steps"], b["reward"], b["last_frame"]), stem
        lines.append("\t".join([stem, str(action_seed), str(a["steps"]), str(a["last_frame"]), str(a["reward"]),
                                f"{a['digest']:016x}", f"{a['final']:016x}", f"{b['final']:016x}"]))
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
