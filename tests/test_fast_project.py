"""The compiled raceline projection (envs/fast_project.py) is `ReferencePath.project` bit for bit."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from envs.fast_project import CompiledReferencePath, reference_path
from pwl.core.planning import ReferencePath
from pwl.core.track import load_waypoints


def ring(n: int, radius: float = 4.0) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full(n, 2.0), a + math.pi / 2, np.zeros(n)])


def skir() -> np.ndarray:
    return load_waypoints(Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir" / "skir_raceline.csv")[0]


@pytest.mark.parametrize("waypoints", [skir, lambda: ring(400), lambda: ring(7)], ids=["skir", "ring400", "ring7"])
def test_projection_equals_the_python_method_bit_for_bit(waypoints):
    """Points near and far from the line (on waypoints, beside them, across a hairpin), with no hint, hints
    beside the nearest waypoint and hints that wrap over the seam: the same (s, index, lateral), same types."""
    wp = waypoints()
    fast, slow = CompiledReferencePath(wp), ReferencePath(wp)
    rng = np.random.default_rng(3)
    for k in range(20000):
        i = int(rng.integers(len(wp)))
        spread = (0.0, 1e-3, 0.3, 2.0)[k % 4]
        p = wp[i, :2] + rng.normal(0.0, spread, 2)
        hint = None if k % 7 == 0 else int((i + rng.integers(-8, 9)) % len(wp))
        if k % 11 == 0:
            hint = int(rng.choice([0, 1, len(wp) - 1]))  # windows across the seam
        got, want = fast.project(p, hint=hint), slow.project(p, hint=hint)
        assert got == want, (k, p, hint, got, want)
        assert [type(v) for v in got] == [float, int, float]


def test_the_env_projects_with_it_unless_jit_is_off(monkeypatch):
    assert type(reference_path(ring(50))) is CompiledReferencePath
    monkeypatch.setenv("PWL_JIT", "0")
    assert type(reference_path(ring(50))) is ReferencePath
