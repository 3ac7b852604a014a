"""Shared fixtures: paths to the shipped tracks and small synthetic maps written to tmp dirs."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"


@pytest.fixture
def skir():
    return SKIR


