"""Every registered controller: finite, clipped commands on the edge cases a planner can produce."""
import math

import numpy as np
import pytest

from pwl.core import registry
from pwl.core.interfaces import VehicleParams

VEH = VehicleParams()


def straight_path(length=4.0, n=10, v=2.0, x0=-1.0):
    xs = x0 + np.linspace(0.0, length, n)
    return np.column_stack([xs, np.zeros(n), np.full(n, v), np.zeros(n)])


EDGE_CASES = [
    ((0.0, 0.0, 0.0, 0.0), straight_path(length=0.3, n=2)),            # 2-point path, v = 0
    ((0.0, 5.0, 2.0, 0.0), straight_path()),                           # far from the path
    ((0.0, 0.0, 2.0, math.pi), straight_path()),                       # facing backwards
    ((3.0, 0.0, 2.0, 0.0), straight_path()),                           # standing on the end point
    ((9.0, 0.0, 2.0, 0.0), straight_path()),                           # past the end
    ((0.0, 0.0, 2.0, 0.0), straight_path()[:1]),                       # one point
    ((0.0, 0.0, -1.0, 0.0), np.repeat(straight_path(n=3), 2, axis=0)),  # duplicates, reversing
]


@pytest.mark.parametrize("name", registry.names("controller"))
@pytest.mark.parametrize("state, path", EDGE_CASES)
def test_edge_cases_give_finite_clipped_commands(name, state, path):
    ctrl = registry.make("controller", name)
    ctrl.set_path(path)
    steer, speed = ctrl.control(np.array(state))
    assert isinstance(steer, float) and isinstance(speed, float)
    assert math.isfinite(steer) and math.isfinite(speed)
    assert abs(steer) <= VEH.max_steer


@pytest.mark.parametrize("name", registry.names("controller"))
def test_straight_path_ahead_gives_zero_steering(name):
    ctrl = registry.make("controller", name)
    ctrl.set_path(straight_path(x0=0.0))
    for _ in range(10):
        steer, speed = ctrl.control(np.array([0.0, 0.0, 2.0, 0.0]))
        assert steer == pytest.approx(0.0, abs=1e-6) and speed == pytest.approx(2.0, abs=1e-6)
