"""Scan filters applied before a policy sees the lidar (`env.lidar_filter`), in the simulator
(envs/path_env.py) and on the car (pwl/ros/pipeline.py) alike.

`fill_dropouts`: a beam with no return reads the range maximum; a real lidar drops single beams on dark or
glancing surfaces, and a beam that reads 30 m beside neighbours at 2 m is a hole in a box, not free space.
Each such beam takes the smaller of its two neighbours' readings when at least one of them has a return
(the nearer surface: the conservative choice at an edge), and keeps the maximum otherwise (free space
stays free). Beams with a return are never changed; the neighbours are read before any beam is filled, so
the result does not depend on the beam order and equals the input wherever there is no gap.
"""
from __future__ import annotations

import numpy as np

LIDAR_FILTERS = ("none", "fill_dropouts")


def fill_dropouts(ranges, range_max: float) -> np.ndarray:
    """`ranges` (n,) with every beam at or beyond `range_max` that has a neighbour with a return set to the
    nearer neighbour's range (a new array of the input's float dtype; beams 0 and n-1 have one neighbour)."""
    r = np.asarray(ranges)
    if not np.issubdtype(r.dtype, np.floating):
        r = r.astype(float)
    gap = r >= range_max
    if not gap.any():
        return r.copy()
    big = np.array([np.inf], dtype=r.dtype)
    left = np.concatenate([big, r[:-1]])
    right = np.concatenate([r[1:], big])
    near = np.minimum(left, right)
    return np.where(gap & (near < range_max), near, r)
