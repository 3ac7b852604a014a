"""Planning: horizon paths cut from the reference waypoints, car/world frames, offsets (paper eq. 4).

Shared by the env, the experts that label demonstrations, the renderer and the baselines, so the
geometry of a planning step exists in exactly one place:

    s0 = project(pose)            closest point on the closed reference loop (wrap-around)
    t_h = horizon(s0)             H points evenly by arc length over speed * predict_time
    local = world_to_car(t_h)     the policy's view of the path
    t_m = modified_path(t_h, o)   t_h moved by offsets o along its left unit normals
"""
from __future__ import annotations

import math

import numpy as np

from pwl.core.geometry import left_normals, path_heading, wrap_angle  # noqa: F401  (re-exported)


class ReferencePath:
    """A closed reference loop (waypoints (n, 5) `[x, y, v, theta, kappa]`) with arc-length lookups.

    `s` is the arc length from waypoint 0 along the row order; s and s + length are the same point,
    and every lookup wraps, so there is no seam at s = 0 = L.
    """

    def __init__(self, waypoints: np.ndarray):
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] < 4 or len(wp) < 3:
            raise ValueError(f"waypoints must be (n >= 3, 5), got {wp.shape}")
        self.waypoints = wp
        self.n = len(wp)
        closed = np.vstack([wp, wp[:1]])
        seg = np.diff(closed[:, :2], axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(self.seg_len <= 0):
            raise ValueError("waypoints contain consecutive duplicates")
        self.seg_dir = seg / self.seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])  # (n + 1,)
        self.length = float(self.s[-1])
        self._x, self._y, self._v = closed[:, 0], closed[:, 1], closed[:, 2]
        self._c, self._sn = np.cos(closed[:, 3]), np.sin(closed[:, 3])
        # Half-width of the local search window, in waypoints: ~3 m of track either way.
        self._window = int(min(self.n // 2, math.ceil(3.0 / max(self.seg_len.min(), 1e-3)) + 2))
        # Contiguous copies and plain-float lists of the same numbers, for the per-step lookups.
        self._wx, self._wy = np.ascontiguousarray(wp[:, 0]), np.ascontiguousarray(wp[:, 1])
        self._segs = list(zip(wp[:, 0].tolist(), wp[:, 1].tolist(), self.seg_dir[:, 0].tolist(),
                              self.seg_dir[:, 1].tolist(), self.seg_len.tolist(), self.s[:-1].tolist()))
        self._linspaces: dict[tuple[float, int], np.ndarray] = {}

    # ---------------------------------------------------------------- closest point

    def closest_index(self, xy, hint: int | None = None) -> int:
        """Index of the nearest waypoint; with `hint`, searched in a window around it (wrapping).

        The local search keeps the car on its own stretch of track where the loop passes close to
        itself (hairpins), and is O(window) instead of O(n).
        """
        px, py = float(xy[0]), float(xy[1])
        if hint is None or 2 * self._window + 1 >= self.n:
            d = (self._wx - px) ** 2 + (self._wy - py) ** 2
            return int(np.argmin(d))
        lo, hi = hint - self._window, hint + self._window + 1
        if 0 <= lo and hi <= self.n:  # no wrap: the same points in the same order, as a slice
            d = (self._wx[lo:hi] - px) ** 2 + (self._wy[lo:hi] - py) ** 2
            return lo + int(np.argmin(d))
        idx = np.arange(lo, hi) % self.n
        d = (self.waypoints[idx, 0] - px) ** 2 + (self.waypoints[idx, 1] - py) ** 2
        return int(idx[np.argmin(d)])

    def project(self, xy, hint: int | None = None) -> tuple[float, int, float]:
        """Projection of `xy` onto the polyline: (s, closest waypoint index, signed lateral error).

        The lateral error is the distance to the polyline, positive to the left of the direction
        of travel (this is the cross-track error, CTE).
        """
        i = self.closest_index(xy, hint)
        px, py = float(xy[0]), float(xy[1])
        best = None
        segs = self._segs
        for k in ((i - 1) % self.n, i):  # the two segments meeting at waypoint i
            x0, y0, dx, dy, seg_len, s0 = segs[k]
            t = min(max((px - x0) * dx + (py - y0) * dy, 0.0), seg_len)
            fx, fy = x0 + t * dx, y0 + t * dy
            dist2 = (px - fx) ** 2 + (py - fy) ** 2
            if best is None or dist2 < best[0]:
                # sign from cross(direction, point - foot): positive on the left
                best = (dist2, s0 + t, dx * (py - fy) - dy * (px - fx))
        _, s, cross = best
        lateral = math.copysign(math.sqrt(best[0]), cross) if best[0] > 0 else 0.0
        return float(s % self.length), i, lateral

    # ---------------------------------------------------------------- sampling

    def sample(self, s: np.ndarray) -> np.ndarray:
        """Points (k, 4) `[x, y, v, theta]` at arc lengths `s` (any real numbers: they wrap)."""
        s = np.mod(s, self.length)
        knots = self.s
        out = np.empty((len(s), 4))  # filled column by column (what np.stack of the columns gives)
        out[:, 0] = np.interp(s, knots, self._x)
        out[:, 1] = np.interp(s, knots, self._y)
        out[:, 2] = np.interp(s, knots, self._v)
        # Heading interpolated on the unit circle, so +-pi is not averaged to 0.
        np.arctan2(np.interp(s, knots, self._sn), np.interp(s, knots, self._c), out=out[:, 3])
        return out

    def horizon(self, s0: float, distance: float, points: int, speed: float | None = None) -> np.ndarray:
        """Horizon path t_h: `points` samples evenly by arc length over [s0, s0 + distance].

        Both ends included. `speed` overrides the waypoints' v (the paper drives at a fixed 2 m/s).
        """
        key = (distance, points)
        if key not in self._linspaces:  # the same few (distance, points) every step: made once
            if len(self._linspaces) >= 8:
                self._linspaces.clear()
            self._linspaces[key] = np.linspace(0.0, distance, points)
        path = self.sample(s0 + self._linspaces[key])
        if speed is not None:
            path[:, 2] = speed
        return path

    def advance(self, s_old: float, s_new: float) -> float:
        """Signed arc length travelled from s_old to s_new, across the seam (|ds| < length / 2)."""
        ds = (s_new - s_old) % self.length
        return ds - self.length if ds > 0.5 * self.length else ds


# --------------------------------------------------------------------------- frames


def world_to_car(points: np.ndarray, pose) -> np.ndarray:
    """World xy (k, 2+) -> car frame (k, 2) of `pose` (x, y, theta): x forward, y left (T_w^c)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    dx = points[:, 0] - x
    dy = points[:, 1] - y
    out = np.empty((len(dx), 2), dx.dtype)  # [c dx + s dy, -s dx + c dy] in place (no np.stack)
    u, v = out[:, 0], out[:, 1]
    np.multiply(dx, c, out=u)
    u += s * dy
    np.multiply(dx, -s, out=v)
    v += c * dy
    return out


def car_to_world(points: np.ndarray, pose) -> np.ndarray:
    """Car-frame xy (k, 2) of `pose` (x, y, theta) -> world xy (k, 2) (T_c^w)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    return np.stack([x + c * points[:, 0] - s * points[:, 1], y + s * points[:, 0] + c * points[:, 1]], axis=1)


def modified_path(horizon_path: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Modified path t_m (paper eq. 4): horizon points moved by `offsets` along their left normals.

    T_c^w(T_w^c t_h + o) with o along the normals equals t_h + o n in the world frame (rotations
    preserve normals). Speeds are kept; headings are those of the moved points' geometry, so a
    controller sees the direction of the path it is asked to track.
    """
    o = np.asarray(offsets, dtype=float)
    out = horizon_path.copy()
    if not o.any():
        return out
    theta = horizon_path[:, 3]  # += o * left normal (-sin, cos); x + o * -sin is x - o * sin exactly
    out[:, 0] -= o * np.sin(theta)
    out[:, 1] += o * np.cos(theta)
    out[:, 3] = path_heading(out[:, 0:2])
    return out


def lateral_offsets(horizon_path: np.ndarray, driven_xy: np.ndarray) -> np.ndarray:
    """Offsets o that move each horizon point onto the polyline `driven_xy` along its left normal.

    The inverse of `modified_path`: for every horizon point, the signed distance along its normal
    to the first crossing with the driven path (nearest crossing if several). Points whose normal
    line does not meet the driven path get the signed lateral distance to its nearest point.
    Used to label demonstrations with the path an expert actually drove (paper eq. 5a).
    """
    p = horizon_path[:, None, 0:2]  # (H, 1, 2)
    n = left_normals(horizon_path[:, 3])[:, None, :]  # (H, 1, 2)
    a = driven_xy[None, :-1, :]  # (1, m-1, 2) segment starts
    d = (driven_xy[1:] - driven_xy[:-1])[None]  # segment vectors
    # Solve p + o n = a + u d for (o, u) per horizon point and segment.
    det = n[..., 0] * (-d[..., 1]) - n[..., 1] * (-d[..., 0])
    r = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        o = (r[..., 0] * (-d[..., 1]) - r[..., 1] * (-d[..., 0])) / det
        u = (n[..., 0] * r[..., 1] - n[..., 1] * r[..., 0]) / det
    valid = (np.abs(det) > 1e-12) & (u >= 0.0) & (u <= 1.0)
    o_valid = np.where(valid, o, np.inf)
    best = np.argmin(np.abs(o_valid), axis=1)
    out = o_valid[np.arange(len(best)), best]
    missing = ~np.isfinite(out)
    if np.any(missing):  # fall back to the signed distance to the nearest driven point
        diff = driven_xy[None, :, :] - horizon_path[missing, None, 0:2]
        j = np.argmin(np.einsum("hmk,hmk->hm", diff, diff), axis=1)
        nearest = diff[np.arange(len(j)), j]
        out[missing] = np.einsum("hk,hk->h", nearest, n[missing, 0, :])
    return out


def start_state(path: np.ndarray) -> tuple[float, float]:
    """The car's own lateral offset e and heading slope de/ds relative to a car-frame path at its start."""
    t0 = path[1] - path[0]
    t0 = t0 / max(math.hypot(t0[0], t0[1]), 1e-9)
    e = float(path[0, 0] * t0[1] - path[0, 1] * t0[0])  # (car - p0) . left normal
    slope = min(max(math.tan(-math.atan2(t0[1], t0[0])), -1.0), 1.0)  # d e / d s, clipped to [-1, 1]
    return e, float(slope)


def candidate_offsets(P0: np.ndarray, P1: np.ndarray, P2: np.ndarray, e: float, slope: float,
                      max_offset: float) -> np.ndarray:
    """The lattice's candidates (agents/lattice.py) from their tables and the start state (`start_state`):
    clip(P0 + e P1 + slope P2, +-max_offset); the simulator's planner and the car's exported classifier
    (pwl/ros/policy.py) both compute them here."""
    return np.clip(P0 + e * P1 + slope * P2, -max_offset, max_offset)
