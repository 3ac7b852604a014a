r"""Friction-limited speed profile of a closed line.

v_i <= min(v_max, sqrt(a_lat_max / |kappa_i|)); a forward pass accelerates with what the friction
ellipse leaves, a_long_max sqrt(1 - (v^2 |kappa| / a_lat_max)^2), a backward pass brakes the same
way with a_brake_max. Both passes start at the slowest point of the lap, where the speed is known
to sit on its limit, and run once around the loop, so the profile closes over the seam.
"""
from __future__ import annotations

import math

import numpy as np


def speed_profile(kappa: np.ndarray, ds: float, v_max: float = 8.0, a_lat_max: float = 6.0,
                  a_long_max: float = 4.0, a_brake_max: float = 6.0
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-loop speeds v (m,), accelerations a (m,) and lap time for evenly spaced points.

    a[i] is the constant acceleration from point i to point i+1 (the last one closes the loop).
    """
    kappa = np.abs(np.asarray(kappa, dtype=float))
    with np.errstate(divide="ignore"):
        v_lim = np.minimum(v_max, np.sqrt(a_lat_max / np.maximum(kappa, 1e-12)))
    m = len(kappa)
    start = int(np.argmin(v_lim))  # the speed sits on its limit here: a safe seam for both passes

    def pass_(order: np.ndarray, a_max: float, cap: np.ndarray) -> np.ndarray:
        v = cap.copy()
        for prev, cur in zip(order[:-1], order[1:]):
            used = min(1.0, v[prev] ** 2 * kappa[prev] / a_lat_max)
            a = a_max * math.sqrt(1.0 - used * used)  # friction ellipse
            v[cur] = min(cap[cur], math.sqrt(v[prev] ** 2 + 2.0 * a * ds))
        return v

    order = np.roll(np.arange(m), -start)                      # start, start+1, ..., start-1
    v = pass_(np.append(order, start), a_long_max, v_lim)                  # accelerate forwards
    v = pass_(np.concatenate([[start], order[::-1]]), a_brake_max, v)      # brake, backwards
    v_next = np.roll(v, -1)
    accel = (v_next ** 2 - v ** 2) / (2.0 * ds)
    lap_time = float(np.sum(2.0 * ds / (v + v_next)))
    return v, accel, lap_time
