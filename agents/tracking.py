"""Moving objects from consecutive lidar scans, for the lattice planner (agents/lattice.py, issue 23).

What the planner sees is the scan and the horizon path in the car frame: no pose, no odometry. Positions
are therefore kept in Frenet coordinates of the horizon path (s along it, l along its left normal), which is
cut from the fixed raceline at the car's projection: l is independent of where the car is, and s is
measured from the car's projection, which advances by the car's own arc length along the raceline per
planning step, ds = v dt cos(psi) / (1 - kappa e) (v the reference speed, psi and e the car's heading and
lateral error relative to the path, kappa the path's curvature at its start).

Per scan, the obstacle clusters of the planner (short clusters standing in front of what is behind them)
are reduced to their centroid and extent; each is associated with the nearest track predicted from the
previous scan (constant velocity) within `gate_m`, else starts a new track. Velocities are the centroid's
displacement per planning step, smoothed exponentially (`alpha`); a track is moving once it has been seen
`confirm` times and its speed relative to the track exceeds `min_speed_mps` along or `min_lateral_mps`
across. A centroid shifts as the visible faces of an object change (a car seen from behind, then from the
side): the smoothing and the thresholds keep static boxes static, and the planner treats a confirmed
mover as moving until it is lost.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Track:
    """One tracked object: centroid (s, l) in the current path frame, velocity, extent, hits."""

    s: float
    l: float
    vs: float = 0.0
    vl: float = 0.0
    hits: int = 1
    misses: int = 0
    moving: bool = False
    ident: int = 0


class MotionTracker:
    """Nearest-neighbour tracking of obstacle clusters across planning steps (module docstring)."""

    def __init__(self, dt: float, gate_m: float = 0.6, alpha: float = 0.5, confirm: int = 3,
                 min_speed_mps: float = 0.4, min_lateral_mps: float = 0.15, max_misses: int = 3):
        self.dt = float(dt)
        self.gate_m, self.alpha, self.confirm = gate_m, alpha, confirm
        self.min_speed, self.min_lateral, self.max_misses = min_speed_mps, min_lateral_mps, max_misses
        self.tracks: list[Track] = []
        self._next = 0

    def reset(self) -> None:
        self.tracks = []
        self._next = 0

    def update(self, centroids: np.ndarray, ds_ego: float) -> list[Track]:
        """Associate this scan's cluster centroids (k, 2) [s, l] (path frame now; the car moved `ds_ego` along
        the raceline since the last scan) with the tracks; returns the track of each centroid, in order."""
        dt = self.dt
        for t in self.tracks:  # predicted into the current frame
            t.s += t.vs * dt - ds_ego
            t.l += t.vl * dt
        c = np.asarray(centroids, float).reshape(-1, 2)
        out: list[Track | None] = [None] * len(c)
        free = list(range(len(self.tracks)))
        if len(c) and free:
            P = np.array([[self.tracks[j].s, self.tracks[j].l] for j in free])
            D = np.hypot(c[:, None, 0] - P[None, :, 0], c[:, None, 1] - P[None, :, 1])
            # greedy nearest pairs (few objects): the closest pair first
            for _ in range(min(len(c), len(free))):
                i, j = np.unravel_index(np.argmin(D), D.shape)
                if not D[i, j] <= self.gate_m:
                    break
                t = self.tracks[free[j]]
                a = self.alpha if t.hits > 1 else 1.0  # the first velocity is the first displacement
                vs_meas = t.vs + (c[i, 0] - t.s) / dt  # predicted t.s already holds t.vs dt
                vl_meas = t.vl + (c[i, 1] - t.l) / dt
                t.vs = (1 - a) * t.vs + a * vs_meas
                t.vl = (1 - a) * t.vl + a * vl_meas
                t.s, t.l = float(c[i, 0]), float(c[i, 1])
                t.hits += 1
                t.misses = -1  # seen this step (incremented to 0 below)
                t.moving = t.moving or (t.hits >= self.confirm and
                                        (abs(t.vs) > self.min_speed or abs(t.vl) > self.min_lateral))
                out[i] = t
                D[i, :] = np.inf
                D[:, j] = np.inf
        for t in self.tracks:
            t.misses += 1
        self.tracks = [t for t in self.tracks if t.misses <= self.max_misses]
        for i, t in enumerate(out):
            if t is None:
                t = Track(float(c[i, 0]), float(c[i, 1]), ident=self._next)
                self._next += 1
                self.tracks.append(t)
                out[i] = t
        return out  # type: ignore[return-value]


def ego_advance(v: float, dt: float, e: float, slope: float, kappa: float) -> float:
    """The car's arc length along the path per planning step: v dt cos(psi) / (1 - kappa e), psi = atan(slope)."""
    denom = 1.0 - kappa * e
    return v * dt * math.cos(math.atan(slope)) / (denom if denom > 0.2 else 0.2)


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
