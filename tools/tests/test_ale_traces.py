"""The ale-py traces the rollout crate's emulator test compares against:
reproducible from their generator with the pinned ale-py, and defined as its
docstring says."""

from __future__ import annotations

import sys

import numpy as np

from conftest import REPO

DATA = REPO / "crates" / "rollout" / "tests" / "data"
sys.path.insert(0, str(DATA))

import make_ale_py_traces as traces  # noqa: E402


def test_screen_hash_is_the_weighted_sum_mod_2_64():
    screen = np.array([[1, 2], [3, 255]], dtype=np.uint8)
    want = sum(int(p) * (2654435761 * i + 1) for i, p in enumerate([1, 2, 3, 255])) % 2**64
    assert traces.screen_hash(screen) == want
    # Large screens wrap mod 2^64 exactly as Python's integers do.
    big = np.full((250, 160), 255, dtype=np.uint8)
    assert traces.screen_hash(big) == sum(255 * (2654435761 * i + 1) for i in range(250 * 160)) % 2**64


def test_fold_wraps_negative_rewards():
    d = traces.fold(5, 2**64 - 1, -3, 4, True)
    assert d == ((((5 * 31 + 2**64 - 1) * 31 - 21) * 31 + 52) * 31 + 1) % 2**64
    assert traces.fold(5, 0, 1, 0, False) != traces.fold(5, 0, -1, 0, False)


def test_committed_traces_are_what_the_generator_writes(tmp_path):
    out = tmp_path / "traces.tsv"
    assert traces.main(["--out", str(out)]) == 0
    new, old = out.read_text(), (DATA / "ale-py-traces.tsv").read_text()
    changed = [a.split("\t")[0] for a, b in zip(new.splitlines(), old.splitlines()) if a != b]
    assert new == old, f"ale-py's traces changed for: {changed}"
    assert len(old.splitlines()) == 4 + len(traces.rom_stems()) == 64
