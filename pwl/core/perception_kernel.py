"""The obstacle clusters' centroids of a scan, compiled (pwl/core/perception.py `ObjectFeatures.centroids`): the
rule of `obstacle_beams` in one pass over the beams, without its dozen numpy calls (tests/test_moving_objects.py
checks it against them). numba is imported only when this module is (`PWL_JIT=0`: the numpy path)."""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def obstacle_centroids(r, cos, sin, lidar_offset, range_max, dtheta, gap_m, jump_m, extent_m):
    """Car-frame centroids (k, 2) of the hits of the scan's obstacle clusters (`obstacle_beams`)."""
    n = len(r)
    px = lidar_offset + r * cos
    py = r * sin
    hit = r < range_max * 0.999
    out = np.empty((n, 2))
    k = 0
    first = 0
    for i in range(n):
        if i < n - 1 and hit[i] and hit[i + 1]:
            gap = max(gap_m, 3.0 * dtheta * min(r[i], r[i + 1]))
            dx, dy = px[i + 1] - px[i], py[i + 1] - py[i]
            if dx * dx + dy * dy < gap * gap:
                continue  # beam i + 1 is in the same cluster
        last = i
        ext = math.hypot(px[last] - px[first], py[last] - py[first])
        before = range_max if first == 0 or not hit[first - 1] else r[first - 1]
        after = range_max if last == n - 1 or not hit[last + 1] else r[last + 1]
        r_first = r[first] if hit[first] else range_max
        r_last = r[last] if hit[last] else range_max
        if ext < extent_m and hit[first] and before > r_first + jump_m and after > r_last + jump_m:
            sx, sy, c = 0.0, 0.0, 0
            for j in range(first, last + 1):
                if hit[j]:
                    sx += px[j]
                    sy += py[j]
                    c += 1
            out[k, 0] = sx / c
            out[k, 1] = sy / c
            k += 1
        first = i + 1
    return out[:k]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def frenet_points(points, path):
    """(s, l) of points (P, 2) on the polyline `path` (H, 2), ends extended: `perception.frenet`, point by point."""
    h = path.shape[0]
    seg_len = np.empty(h - 1)
    ux = np.empty(h - 1)
    uy = np.empty(h - 1)
    S = np.zeros(h)
    for j in range(h - 1):
        dx, dy = path[j + 1, 0] - path[j, 0], path[j + 1, 1] - path[j, 1]
        n = max(math.hypot(dx, dy), 1e-9)
        seg_len[j], ux[j], uy[j] = n, dx / n, dy / n
        S[j + 1] = S[j] + n
    s = np.empty(len(points))
    lat = np.empty(len(points))
    for i in range(len(points)):
        best = np.inf
        for j in range(h - 1):
            rx, ry = points[i, 0] - path[j, 0], points[i, 1] - path[j, 1]
            t = rx * ux[j] + ry * uy[j]
            lo = -np.inf if j == 0 else 0.0
            hi = np.inf if j == h - 2 else seg_len[j]
            tc = min(max(t, lo), hi)
            cross = ux[j] * ry - uy[j] * rx
            d2 = (t - tc) ** 2 + cross ** 2
            if d2 < best:
                best, s[i], lat[i] = d2, S[j] + tc, cross
    return s, lat
