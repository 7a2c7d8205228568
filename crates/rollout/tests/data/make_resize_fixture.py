"""Writes the OpenCV INTER_AREA reference outputs the resize test compares
against (run once by hand; needs `pip install opencv-python-headless numpy`).

Inputs are generated, not stored: the same generators live in
tests/preprocess.rs. Outputs: <name>.area84.bin, 84*84 raw uint8 each.
"""
import os
import sys

import cv2
import numpy as np

MASK = (1 << 64) - 1


def lcg_frame(h, w, seed):
    x = seed
    out = np.empty(h * w, dtype=np.uint8)
    for i in range(h * w):
        x = (x * 6364136223846793005 + 1442695040888963407) & MASK
        out[i] = x >> 56
    return out.reshape(h, w)


def gradient_frame(h, w):
    y, x = np.mgrid[0:h, 0:w]
    return ((3 * x + 7 * y) % 256).astype(np.uint8)


CASES = {
    "noise210x160": lcg_frame(210, 160, 1),
    "noise250x160": lcg_frame(250, 160, 2),
    "gradient210x160": gradient_frame(210, 160),
    "noise97x131": lcg_frame(97, 131, 3),
}

if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    for name, img in CASES.items():
        out = cv2.resize(img, (84, 84), interpolation=cv2.INTER_AREA)
        assert out.shape == (84, 84) and out.dtype == np.uint8
        out.tofile(os.path.join(here, name + ".area84.bin"))
    print("opencv", cv2.__version__, file=sys.stderr)
