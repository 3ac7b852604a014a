"""Moving objects in space-time, for the lattice planner (agents/lattice.py, issue 23).

The clusters, their tracks and the car's own advance along the path are pwl/core/perception.py's (shared with
the observation component `moving_objects`); here a tracked mover's points are placed where the car would meet
them.
"""
from __future__ import annotations

import math

import numpy as np

from pwl.core.perception import MotionTracker, Track, ego_advance

__all__ = ["MotionTracker", "Track", "ego_advance", "space_time_points"]


def space_time_points(s: np.ndarray, l: np.ndarray, vs: float, vl: float, v_ego: float, length: float,
                      ds: float, front: float, rear: float, min_gap: float = 0.1,
                      spread: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A moving object's points placed where the car's footprint would meet them, as rows of the planner's grid.

    The car's rear axle reaches station sigma at t = sigma / v_ego, and its footprint then covers
    [sigma - rear, sigma + front]; the object's point s is then at s + r sigma (r = vs / v_ego). The object
    [s_lo, s_hi] (its visible faces, extended forward to `length`: its unseen part) overlaps the footprint for
    sigma in [(s_lo - front) / (1 - r), (s_hi + rear) / (1 - r)] (r < 1: it is caught up with; r > 1 the ends
    swap: it pulls away, and only overlaps until then; |1 - r| is kept above `min_gap`: an object at the car's
    own speed stays where it is relative to it for 1 / min_gap times the distance). The grid tests a candidate
    at station sigma against the rows [sigma - rear, sigma + front], so stations [a, b] are rows
    [a + front, b - rear] (at least one row): those are filled every `ds`, over the object's lateral extent
    shifted by vl sigma / v_ego (and widened by `spread` m/s x the time to the row either way: an object that
    may turn, e.g. a car that blocks). r = 0: the object where it is."""
    s = np.asarray(s, float)
    l = np.asarray(l, float)
    if not len(s):
        return s, l
    v_ego = max(v_ego, 1e-3)
    g = 1.0 - vs / v_ego
    if abs(g) < min_gap:
        g = math.copysign(min_gap, g)
    s_lo, s_hi = float(s.min()), float(s.max())
    s_hi = max(s_hi, s_lo + length)
    a, b = sorted(((s_lo - front) / g, (s_hi + rear) / g))
    row_lo = a + front
    row_hi = max(b - rear, row_lo)
    sigma = np.linspace(row_lo, row_hi, max(int(math.ceil((row_hi - row_lo) / ds)) + 1, 2))
    if spread <= 0.0:
        L = np.unique(np.round(l / 0.02) * 0.02)  # the lateral extent, 2 cm apart
        S_all = np.repeat(sigma, len(L))
        L_all = np.tile(L, len(sigma))
        return S_all, L_all + vl * np.maximum(S_all, 0.0) / v_ego
    # the lateral extent widened by `spread` m/s either way over the time to each row (it may turn)
    t = np.maximum(sigma, 0.0) / v_ego
    lo = float(l.min()) + vl * t - spread * t
    hi = float(l.max()) + vl * t + spread * t
    n = np.maximum(np.ceil((hi - lo) / 0.02).astype(int) + 1, 2)
    S_all = np.repeat(sigma, n)
    frac = np.concatenate([np.linspace(0.0, 1.0, k) for k in n])
    return S_all, np.repeat(lo, n) + frac * np.repeat(hi - lo, n)
