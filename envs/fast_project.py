"""The env's projection onto the raceline, compiled (numba): `ReferencePath.project` in one call.

Every planning step projects the ego's rear axle onto the raceline (its progress, the horizon path's start), and
each opponent's (envs/opponents.py). `ReferencePath.project` (pwl/core/planning.py) finds the nearest waypoint in
a window around the last one (numpy over ~40 points) and then the foot on the two segments meeting there (Python
floats): ~10 µs, most of it numpy's per-call overhead. `project` here runs the same float operations in the same
order (the squared distances, the first smallest in the window's order, the clamped foot, its signed distance),
so the results equal the Python method's bit for bit (tests/test_fast_project.py) and an experiment gives the
same episodes.csv with or without it. `PWL_JIT=0` in the environment keeps the Python method.
"""
from __future__ import annotations

import math
import os

import numba
import numpy as np

from pwl.core.planning import ReferencePath


@numba.njit(cache=True, nogil=True)
def project(wx, wy, segs, length, window, px, py, hint, two):
    """(s, index of the nearest waypoint, signed lateral error) as `ReferencePath.project`; hint < 0: none.
    `two` is 2.0, passed in so the foot's squared distance is libm's pow(d, 2.0) as Python's `d ** 2` (a
    constant exponent would compile to d * d, which differs from it in the last bit for ~0.1 % of d)."""
    n = wx.shape[0]
    if hint < 0 or 2 * window + 1 >= n:
        lo, hi = 0, n
    else:
        lo, hi = hint - window, hint + window + 1
    best_d, i = np.inf, 0
    for k in range(lo, hi):
        j = k % n
        ex = wx[j] - px
        ey = wy[j] - py
        d = ex * ex + ey * ey
        if d < best_d:  # the first smallest, as np.argmin
            best_d, i = d, j
    best2, best_s, best_cross = np.inf, 0.0, 0.0
    for k in ((i - 1) % n, i):  # the two segments meeting at waypoint i
        x0, y0, dx, dy, seg_len, s0 = segs[k, 0], segs[k, 1], segs[k, 2], segs[k, 3], segs[k, 4], segs[k, 5]
        t = min(max((px - x0) * dx + (py - y0) * dy, 0.0), seg_len)
        fx, fy = x0 + t * dx, y0 + t * dy
        dist2 = (px - fx) ** two + (py - fy) ** two
        if k == (i - 1) % n or dist2 < best2:
            best2, best_s, best_cross = dist2, s0 + t, dx * (py - fy) - dy * (px - fx)
    lateral = math.copysign(math.sqrt(best2), best_cross) if best2 > 0 else 0.0
    return best_s % length, i, lateral


class CompiledReferencePath(ReferencePath):
    """A ReferencePath whose `project` is the compiled one (the same numbers)."""

    def __init__(self, waypoints: np.ndarray):
        super().__init__(waypoints)
        self._seg_table = np.ascontiguousarray(np.array(self._segs, dtype=np.float64).reshape(-1, 6))

    def project(self, xy, hint: int | None = None) -> tuple[float, int, float]:
        return project(self._wx, self._wy, self._seg_table, self.length, self._window, float(xy[0]), float(xy[1]),
                       -1 if hint is None else int(hint), 2.0)


def reference_path(waypoints: np.ndarray) -> ReferencePath:
    """The env's ReferencePath for `waypoints`: compiled projection unless `PWL_JIT=0`."""
    return ReferencePath(waypoints) if os.environ.get("PWL_JIT", "1") == "0" else CompiledReferencePath(waypoints)
