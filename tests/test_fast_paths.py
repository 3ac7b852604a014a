"""The env's fast paths (issue 13) against their plain definitions, float for float.

Each speed-up of the planning step (written-out RK4, plain-float projections, the pruned Polyline
search, the slice window) must give exactly the numbers of the straightforward code it replaced:
the references below are that code, written the obvious way.
"""
import math

import numpy as np

from envs.vehicle import BicycleModel
from pwl.core.geometry import Polyline, drop_repeated_points
from pwl.core.interfaces import VehicleParams
from pwl.core.planning import ReferencePath


def _rk4_reference(m: BicycleModel, steer_des: float, speed_des: float) -> tuple:
    """One substep as the textbook: clipped actuators, then RK4 of f(th, v) = (v cos, v sin, v k)."""
    p, dt = m.p, m.dt
    steer_des = min(max(steer_des, -p.max_steer), p.max_steer)
    max_dsteer = p.max_steer_rate * dt
    steer = m.steer + min(max(steer_des - m.steer, -max_dsteer), max_dsteer)
    speed_des = min(max(speed_des, p.v_min), p.v_max)
    accel = min(max(m.speed_gain * (speed_des - m.v), -p.max_accel), p.max_accel)
    if abs(accel * dt) > abs(speed_des - m.v):
        accel = (speed_des - m.v) / dt
    k = math.tan(steer) / p.wheelbase

    def f(th_, v_):
        return v_ * math.cos(th_), v_ * math.sin(th_), v_ * k

    x, y, th, v, h = m.x, m.y, m.theta, m.v, 0.5 * dt
    k1 = f(th, v)
    k2 = f(th + h * k1[2], v + accel * h)
    k3 = f(th + h * k2[2], v + accel * h)
    k4 = f(th + dt * k3[2], v + accel * dt)
    x = x + dt / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    y = y + dt / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    th = th + dt / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
    return x, y, math.pi - (math.pi - th) % (2.0 * math.pi), min(max(v + accel * dt, p.v_min), p.v_max), steer


def test_bicycle_step_is_the_textbook_rk4_bit_for_bit():
    rng = np.random.default_rng(0)
    m = BicycleModel(VehicleParams(), dt=0.01)
    m.reset(1.0, -2.0, 3.0, v=1.5)
    for _ in range(3000):
        steer, speed = rng.normal(0.0, 0.6), rng.normal(2.0, 8.0)  # beyond both limits at times
        expect = _rk4_reference(m, steer, speed)
        m.step(steer, speed)
        assert (m.x, m.y, m.theta, m.v, m.steer) == expect


def _project_reference(line: Polyline, px: float, py: float) -> tuple[int, float, float]:
    """Every segment visited, the first strictly closest kept."""
    best = (0, 0.0, math.inf)
    for i in range(line.n_seg):
        ax, ay, dx, dy = line.x[i], line.y[i], line.dx[i], line.dy[i]
        t = min(max(((px - ax) * dx + (py - ay) * dy) / line.len2[i], 0.0), 1.0)
        ex, ey = ax + t * dx - px, ay + t * dy - py
        if ex * ex + ey * ey < best[2]:
            best = (i, t, ex * ex + ey * ey)
    return best


def test_polyline_project_pruned_search_equals_the_full_search():
    rng = np.random.default_rng(1)
    for trial in range(600):
        k, scale = int(rng.integers(2, 14)), 10.0 ** rng.uniform(-2, 2)
        if trial % 3 == 0:  # a circle: every segment about as far from its centre
            a = np.linspace(0.0, 2 * np.pi, k)
            xy = np.column_stack([np.cos(a), np.sin(a)]) * scale
        elif trial % 3 == 1:  # folded back on itself: near-ties between far-apart segments
            xy = np.column_stack([np.arange(k) % 2, np.arange(k) * 1e-3]) * scale
        else:
            xy = np.cumsum(rng.normal(size=(k, 2)), axis=0) * scale + rng.normal() * 1e3
        line = Polyline(np.column_stack([xy, np.ones(k), np.zeros(k)]))
        for _ in range(10):
            j = int(rng.integers(len(xy) - 1))
            p = xy[j] + rng.uniform() * (xy[j + 1] - xy[j]) + rng.normal(size=2) * scale * 10.0 ** rng.uniform(-6, 1)
            if trial % 3 == 0 and _ == 0:
                p = np.zeros(2)
            assert line.project(float(p[0]), float(p[1])) == _project_reference(line, float(p[0]), float(p[1]))


def test_polyline_lists_are_numpys_numbers_and_repeated_points_dropped():
    rng = np.random.default_rng(2)
    path = np.column_stack([np.cumsum(rng.normal(size=(12, 2)), axis=0), rng.uniform(1, 3, 12), np.zeros(12)])
    line = Polyline(path)
    d = np.diff(path[:, :2], axis=0)
    assert line.dx == d[:, 0].tolist() and line.dy == d[:, 1].tolist()
    assert line.len2 == (d[:, 0] ** 2 + d[:, 1] ** 2).tolist()
    assert line.seg_len == np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2).tolist()
    repeated = Polyline(np.repeat(path, 2, axis=0))  # every point twice: the same polyline
    assert (repeated.x, repeated.y, repeated.len2) == (line.x, line.y, line.len2)
    single = Polyline(path[:1])  # one point: a 0.1 m segment along its heading
    assert single.n_seg == 1 and math.isclose(single.seg_len[0], 0.1)
    for j in (0, 5, 11):  # a NaN point anywhere: the rows drop_repeated_points keeps, as numpy gives them
        bad = path.copy()
        bad[j, 0] = np.nan
        kept = drop_repeated_points(bad)
        line = Polyline(bad)
        np.testing.assert_array_equal(np.array([line.x, line.y]), kept[:, :2].T)
        np.testing.assert_array_equal(line.len2, np.diff(kept[:, 0]) ** 2 + np.diff(kept[:, 1]) ** 2)


def test_reference_project_with_hint_equals_the_wrapped_window_search():
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    r = 5.0 + 0.5 * np.sin(3 * t)
    wp = np.column_stack([r * np.cos(t), r * np.sin(t), np.full(300, 2.0), t + np.pi / 2, np.zeros(300)])
    ref = ReferencePath(wp)
    rng = np.random.default_rng(3)
    for _ in range(500):
        hint = int(rng.integers(ref.n))
        xy = wp[hint, :2] + rng.normal(size=2) * 0.3
        idx = np.arange(hint - ref._window, hint + ref._window + 1) % ref.n  # the window, wrapping
        d = (wp[idx, 0] - xy[0]) ** 2 + (wp[idx, 1] - xy[1]) ** 2
        assert ref.closest_index(xy, hint) == int(idx[np.argmin(d)])
        i = ref.closest_index(xy, hint)
        best = None
        for k in ((i - 1) % ref.n, i):
            x0, y0 = wp[k, 0], wp[k, 1]
            dx, dy = ref.seg_dir[k]
            u = min(max((xy[0] - x0) * dx + (xy[1] - y0) * dy, 0.0), ref.seg_len[k])
            fx, fy = x0 + u * dx, y0 + u * dy
            dist2 = (xy[0] - fx) ** 2 + (xy[1] - fy) ** 2
            if best is None or dist2 < best[0]:
                best = (dist2, ref.s[k] + u, dx * (xy[1] - fy) - dy * (xy[0] - fx))
        lateral = math.copysign(math.sqrt(best[0]), best[2]) if best[0] > 0 else 0.0
        assert ref.project(xy, hint) == (float(best[1] % ref.length), i, lateral)
