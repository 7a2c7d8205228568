"""The terminal-frame fixture of the rollout crate (dopamine's preprocessing
on ale-py): its hash is the one its docstring defines, and, where the
generator's extra packages and dopamine's sources are at hand, the committed
file is what the generator writes.

The regeneration needs opencv-python-headless and gin-config (not in
tools/requirements.txt: only this generator uses them) and the
`atari_lib.py` of dopamine-rl 4.1.2 and 4.0.2, named by the environment
variables DOPAMINE_ATARI_LIB_NEW and DOPAMINE_ATARI_LIB_OLD; without them
that test is skipped, saying why.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO

DATA = REPO / "crates" / "rollout" / "tests" / "data"
sys.path.insert(0, str(DATA))

import make_terminal_frames as gen  # noqa: E402


def test_frame_hash_is_the_weighted_sum_mod_2_64():
    frame = np.array([[1, 2], [3, 255]], dtype=np.uint8)
    want = sum(int(p) * (2654435761 * i + 1) for i, p in enumerate([1, 2, 3, 255])) % 2**64
    assert gen.frame_hash(frame) == want
    assert gen.frame_hash(np.full((84, 84, 1), 255, np.uint8)) == sum(
        255 * (2654435761 * i + 1) for i in range(84 * 84)) % 2**64


def test_committed_fixture_covers_every_frame_of_a_step():
    rows = [line.split("\t") for line in (DATA / "terminal-frames.tsv").read_text().splitlines()
            if line and not line.startswith("#")]
    assert [(r[0], int(r[1])) for r in rows] == gen.CASES
    assert sorted({int(r[3]) for r in rows}) == [1, 2, 3, 4]
    for r in rows:
        # the two dopamine orders agree exactly where the game ends on frame 1 or 2
        assert (r[6] == r[7]) == (int(r[3]) <= 2), r


def test_committed_fixture_is_what_the_generator_writes(tmp_path):
    missing = [m for m in ("cv2", "gin") if importlib.util.find_spec(m) is None]
    new, old = os.environ.get("DOPAMINE_ATARI_LIB_NEW"), os.environ.get("DOPAMINE_ATARI_LIB_OLD")
    if missing or not new or not old:
        pytest.skip(f"needs {', '.join(missing) or 'cv2, gin'} and DOPAMINE_ATARI_LIB_NEW/OLD "
                    "(see this module's docstring)")
    out = tmp_path / "terminal-frames.tsv"
    assert gen.main([new, old, "--out", str(out)]) == 0
    assert out.read_text() == (DATA / "terminal-frames.tsv").read_text()
