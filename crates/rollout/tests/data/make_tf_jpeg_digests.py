"""Writes tf-jpeg-digests.tsv: what TensorFlow's JPEG round trip makes of real
emulator frames, for tests/jpeg_tensorflow.rs to compare the rollout crate's
round trip (libjpeg-turbo through turbojpeg-sys) with, bit for bit.

Run by hand, in a venv with TensorFlow (not needed by the tests):

    python3 -m venv /work/venvs/tf
    /work/venvs/tf/bin/pip install tensorflow-cpu==2.21.0 ale-py==0.12.1 opencv-python-headless==4.13.0.92
    /work/venvs/tf/bin/python crates/rollout/tests/data/make_tf_jpeg_digests.py

The frames: in each game of GAMES (all among those where the rollout crate's
ALE 0.6 agrees with ale-py 0.12.1 frame for frame, tests/ale_py.rs), the
action sequence of make_ale_py_traces.py (seed 1, no sticky actions, the
LCG from 12345 over the minimal action set, reset after a game over); after
every EVERY-th single frame k, the grayscale screens after frames k-1 and k
are max-pooled and area-resized to 84 x 84 (cv2 INTER_AREA, which the
rollout crate matches bit for bit). The round trip: `tf.io.encode_jpeg(frame,
quality=95)` on the 84 x 84 x 1 frame, with every other argument at TF's
default (grayscale, so chroma_downsampling has nothing to act on), and
`tf.io.decode_jpeg` with its defaults (dct_method "", which TF documents as
its system default, INTEGER_FAST in its libjpeg-turbo build).

One line per frame: rom, frame k, SHA-256 of the 84 x 84 input, SHA-256 of
TF's decoded 84 x 84 output (both raw row-major uint8).
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import cv2
import numpy as np
import tensorflow as tf
from ale_py import ALEInterface, LoggerMode, roms

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import make_ale_py_traces as traces  # noqa: E402

GAMES = ["breakout", "pong", "space_invaders", "ms_pacman", "qbert", "asterix"]
EVERY = 40
OUT = HERE / "tf-jpeg-digests.tsv"


def frames(stem: str):
    """(k, 84 x 84 frame) pairs of one game (see the module docstring)."""
    ale = ALEInterface()
    ale.setInt("random_seed", traces.SEED)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path(stem))
    legal = ale.getLegalActionSet()
    minimal = [a.value for a in ale.getMinimalActionSet()]
    x, prev = traces.ACTION_SEED, ale.getScreenGrayscale()
    for k in range(traces.FRAMES):
        x = (x * 6364136223846793005 + 1442695040888963407) & traces.MASK
        ale.act(legal[minimal[(x >> 33) % len(minimal)]])
        screen = ale.getScreenGrayscale()
        if (k + 1) % EVERY == 0:
            pooled = np.maximum(prev, screen)
            yield k, cv2.resize(pooled, (84, 84), interpolation=cv2.INTER_AREA)
        if ale.game_over():
            ale.reset_game()
        prev = screen


def round_trip(frame: np.ndarray) -> np.ndarray:
    jpeg = tf.io.encode_jpeg(frame[:, :, None], quality=95)
    return tf.io.decode_jpeg(jpeg).numpy()[:, :, 0]


def main() -> int:
    ALEInterface.setLoggerMode(LoggerMode.Error)
    lines = [
        f"# TensorFlow {tf.__version__} JPEG round trip (encode_jpeg quality 95, decode_jpeg defaults),",
        f"# written by make_tf_jpeg_digests.py (its docstring defines the frames): games {','.join(GAMES)},",
        f"# every {EVERY} frames of the ale-py trace. Columns: rom, frame, sha256 of the input, sha256 of TF's output.",
    ]
    changed = 0
    for stem in GAMES:
        for k, frame in frames(stem):
            assert frame.shape == (84, 84) and frame.dtype == np.uint8
            out = round_trip(frame)
            assert out.shape == (84, 84) and out.dtype == np.uint8
            changed += int((out != frame).any())
            digest = [hashlib.sha256(a.tobytes()).hexdigest() for a in (frame, out)]
            lines.append("\t".join([stem, str(k), *digest]))
    OUT.write_text("\n".join(lines) + "\n")
    print(f"{len(lines) - 3} frames, {changed} changed by the round trip", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
