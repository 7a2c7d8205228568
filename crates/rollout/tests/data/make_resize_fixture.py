"""Writes the OpenCV INTER_AREA reference outputs the resize test compares
against (run once by hand; needs `pip install opencv-python-headless numpy`).

Inputs are generated, not stored: the same generators live in
tests/preprocess.rs. Outputs: <name>.area84.bin, 84*84 raw uint8 each, and
for every integer-ratio path of OpenCV's uint8 INTER_AREA (2 x 2 has its own
rounding, (a + b + c + d + 2) >> 2; other integer ratios sum and scale by
1/area in float; 1 x 1 copies) int<h>x<w>to<oh>x<ow>.area.bin, oh*ow raw
uint8 of an LCG noise frame seeded h * 1000 + w.
tools/tests/test_resize_fixture.py checks that the committed files are what
the pinned OpenCV writes.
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

# (h, w, out_h, out_w): every kind of integer ratio, the 2 x 2 one at
# several sizes (84 x 84 output included), 1 on one axis, odd areas, areas
# with exact halves (4, 8, 16, 24), and the identity.
INTEGER_CASES = [
    (168, 168, 84, 84),
    (210, 160, 105, 80),
    (2, 2, 1, 1),
    (98, 134, 49, 67),
    (168, 84, 84, 84),
    (84, 168, 84, 84),
    (252, 252, 84, 84),
    (336, 336, 84, 84),
    (210, 160, 70, 80),
    (160, 210, 80, 70),
    (336, 168, 84, 84),
    (240, 160, 40, 40),
    (588, 420, 84, 84),
    (210, 160, 21, 16),
    (210, 160, 42, 32),
    (84, 84, 84, 84),
    (97, 131, 97, 131),
]


def integer_name(h, w, oh, ow):
    return f"int{h}x{w}to{oh}x{ow}.area.bin"


def write(here):
    for name, img in CASES.items():
        out = cv2.resize(img, (84, 84), interpolation=cv2.INTER_AREA)
        assert out.shape == (84, 84) and out.dtype == np.uint8
        out.tofile(os.path.join(here, name + ".area84.bin"))
    for h, w, oh, ow in INTEGER_CASES:
        assert h % oh == 0 and w % ow == 0, (h, w, oh, ow)
        out = cv2.resize(lcg_frame(h, w, h * 1000 + w), (ow, oh), interpolation=cv2.INTER_AREA)
        assert out.shape == (oh, ow) and out.dtype == np.uint8
        out.tofile(os.path.join(here, integer_name(h, w, oh, ow)))


if __name__ == "__main__":
    write(sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__)))
    print("opencv", cv2.__version__, file=sys.stderr)
