"""Shared paths and helpers of the tools' pytest suite."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parent.parent
REPO = TOOLS.parent
REFERENCE = TOOLS / "reference"
CONVERTER = TOOLS / "convert_checkpoint.py"
MAKE_FIXTURES = REFERENCE / "make_fixtures.py"
FIXTURES = REPO / "tests" / "fixtures"
DATA = Path(__file__).resolve().parent / "data"

for p in (str(TOOLS), str(REFERENCE)):
    if p not in sys.path:
        sys.path.insert(0, p)


def run_converter(*args: object) -> subprocess.CompletedProcess:
    """Run the converter CLI as a user would; returns the finished process."""
    return subprocess.run(
        [sys.executable, str(CONVERTER), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture
def tiny_config():
    """The config of the committed `tiny` fixture."""
    import make_fixtures

    return make_fixtures.FIXTURES[0].config
