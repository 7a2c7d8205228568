"""The OpenCV INTER_AREA outputs the rollout crate's resize tests compare
against (tests/preprocess.rs): reproducible with the pinned OpenCV, so the
committed files are OpenCV's own, for the fractional (ALE) path and every
integer-ratio path."""

from __future__ import annotations

import sys

import numpy as np

from conftest import REPO

DATA = REPO / "crates" / "rollout" / "tests" / "data"
sys.path.insert(0, str(DATA))

import make_resize_fixture as fixture  # noqa: E402


def test_committed_outputs_are_what_opencv_writes(tmp_path):
    fixture.write(str(tmp_path))
    names = [n + ".area84.bin" for n in fixture.CASES] + [
        fixture.integer_name(*c) for c in fixture.INTEGER_CASES
    ]
    changed = [n for n in names if (tmp_path / n).read_bytes() != (DATA / n).read_bytes()]
    assert not changed, f"OpenCV's outputs changed for: {changed}"


def test_two_by_two_rounds_halves_up_other_ratios_to_even():
    # What the Rust code assumes of OpenCV's uint8 paths, checked on the library.
    import cv2

    two = np.array([[1, 2], [3, 4]], dtype=np.uint8)  # mean 2.5
    assert cv2.resize(two, (1, 1), interpolation=cv2.INTER_AREA)[0, 0] == 3
    row = np.array([[2, 3]], dtype=np.uint8)  # 2 x 1, mean 2.5
    assert cv2.resize(row, (1, 1), interpolation=cv2.INTER_AREA)[0, 0] == 2
    four = np.array([[2] * 4, [2] * 4, [3] * 4, [3] * 4], dtype=np.uint8)
    # 4 x 4, mean 2.5: ties to even
    assert cv2.resize(four, (1, 1), interpolation=cv2.INTER_AREA)[0, 0] == 2
