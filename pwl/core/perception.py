"""What moves in front of the car, from the scan and the horizon path alone (issue 23).

The lattice planner (agents/lattice.py) and the observation component `moving_objects` (envs/observations.py,
for a learned planner; the car's node pwl/ros/pipeline.py computes the same) share this perception: no pose, no
odometry but the car's own speed, nothing the car could not sense.

- `obstacle_beams`: the scan's clusters (runs of beams whose hits are a few beam spacings apart) and which are
  obstacles: short (at most `extent_m`) and standing in front of what the beams beside them see.
- `frenet`: points in the coordinates of the car-frame horizon path (s along it, l along its left normal). The
  path is cut from the fixed raceline at the car's projection, so l does not depend on where the car is, and s
  is measured from the car's projection, which advances by the car's own arc length along the raceline per
  planning step, `ego_advance`: ds = v dt cos(psi) / (1 - kappa e) (psi and e the car's heading and lateral
  error relative to the path, kappa the path's curvature at its start).
- `MotionTracker`: per scan, the obstacle clusters' centroids are associated with the nearest track predicted
  from the previous scan (constant velocity) within `gate_m`, else start a new track. Velocities are the
  centroid's displacement per planning step, smoothed exponentially (`alpha`); a track is moving once it has
  been seen `confirm` times and its speed relative to the path exceeds `min_speed_mps` along or
  `min_lateral_mps` across. A centroid shifts as the visible faces of an object change (a car seen from behind,
  then from the side): the smoothing and the thresholds keep static boxes static, and a confirmed mover stays
  moving until it is lost.
- `ObjectFeatures`: the tracks seen in this scan as a fixed-size vector, nearest first: per slot
  [present, s, l, vs, vl, moving] (zeros where fewer objects are seen).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from pwl.core.obs_layout import OBJECT_FEATURES
from pwl.core.planning import start_state

FEATURES = OBJECT_FEATURES  # per slot of `ObjectFeatures`


def segments(path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segment lengths, unit directions and the stations (arc length) of the points of a polyline (H, 2)."""
    seg = np.diff(path, axis=0)
    seg_len = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-9)
    return seg_len, seg / seg_len[:, None], np.concatenate([[0.0], np.cumsum(seg_len)])


def frenet(points: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, l) of points (P, 2) on the polyline `path` (H, 2) (ends extended), and the stations of its points."""
    seg_len, u, S = segments(path)
    rel = points[:, None, :] - path[None, :-1, :]  # (P, K, 2)
    t = rel[..., 0] * u[None, :, 0] + rel[..., 1] * u[None, :, 1]
    lo = np.zeros(len(seg_len))
    hi = seg_len.copy()
    lo[0], hi[-1] = -np.inf, np.inf  # extend the first segment backwards, the last forwards
    tc = np.clip(t, lo, hi)
    cross = u[None, :, 0] * rel[..., 1] - u[None, :, 1] * rel[..., 0]
    d2 = (t - tc) ** 2 + cross ** 2
    k = np.argmin(d2, axis=1)
    idx = np.arange(len(points))
    return S[k] + tc[idx, k], cross[idx, k], S


def start_curvature(path: np.ndarray) -> float:
    """The curvature of a car-frame path (H, 2) at its start (the circle through its first three points)."""
    p0, p1, p2 = path[0], path[1], path[2]
    a, b = p1 - p0, p2 - p1
    return 2.0 * float(a[0] * b[1] - a[1] * b[0]) / max(np.hypot(*a) * np.hypot(*b) * np.hypot(*(p2 - p0)), 1e-9)


def obstacle_beams(r: np.ndarray, pts: np.ndarray, hit: np.ndarray, range_max: float, dtheta: float,
                   gap_m: float, jump_m: float, extent_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The cluster id of every beam, and whether its cluster is an obstacle (module docstring).

    `r` the ranges, `pts` (n, 2) their hits, `hit` which beams returned, `dtheta` the beam spacing [rad]. Hits
    closer than `gap_m` (or 3 beam spacings at their range) are one cluster; an obstacle is at most `extent_m`
    long and nearer by `jump_m` than both beams beside it (or they see nothing): wall fragments seen at grazing
    angles have a nearer neighbour."""
    step = pts[1:] - pts[:-1]
    gap = np.maximum(gap_m, 3.0 * dtheta * np.minimum(r[:-1], r[1:]))
    tight = hit[:-1] & hit[1:] & (np.einsum("ij,ij->i", step, step) < gap ** 2)
    first = np.flatnonzero(np.concatenate([[True], ~tight]))  # clusters are runs of beams
    last = np.concatenate([first[1:] - 1, [len(r) - 1]])
    cluster = np.repeat(np.arange(len(first)), last - first + 1)
    ext = np.hypot(pts[last, 0] - pts[first, 0], pts[last, 1] - pts[first, 1])
    rr = np.where(hit, r, range_max)
    before = np.concatenate([[range_max], rr])[first]  # range of beam first - 1
    after = np.concatenate([rr, [range_max]])[last + 1]
    occludes = (before > rr[first] + jump_m) & (after > rr[last] + jump_m) & hit[first]
    return cluster, ((ext < extent_m) & occludes)[cluster]


@dataclass
class Track:
    """One tracked object: centroid (s, l) in the current path frame, velocity, hits."""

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


class ObjectFeatures:
    """The obstacle clusters of each scan, tracked (`MotionTracker`), as `slots` x `FEATURES` numbers, nearest
    (centroid distance in (s, l)) first; one call per planning step, `reset` at each episode's start.

    Defaults are the lattice planner's (agents/lattice_params.py): the same clusters, the same tracker; the
    centroids here are the mean of each obstacle cluster's hits (the planner's also hold the points it joins
    between hits, and only those near the horizon path)."""

    def __init__(self, beams: int, fov_rad: float, range_max: float, lidar_offset: float, hz: float, slots: int,
                 gap_m: float = 0.15, jump_m: float = 0.1, extent_m: float = 0.8):
        angles = np.linspace(-fov_rad / 2, fov_rad / 2, beams) if beams > 1 else np.zeros(1)
        self._cos, self._sin = np.cos(angles), np.sin(angles)
        self._dtheta = fov_rad / max(beams - 1, 1)
        self.range_max, self.lidar_offset, self.slots = float(range_max), float(lidar_offset), int(slots)
        self.dt = 1.0 / float(hz)
        self.gap_m, self.jump_m, self.extent_m = gap_m, jump_m, extent_m
        self.tracker = MotionTracker(self.dt)
        self._kernel = self._frenet = None
        if os.environ.get("PWL_JIT", "1") != "0":
            from pwl.core.perception_kernel import frenet_points, obstacle_centroids

            self._kernel, self._frenet = obstacle_centroids, frenet_points

    @classmethod
    def of_spec(cls, obs_spec: dict) -> "ObjectFeatures":
        """The component of a policy's obs spec (envs/path_env.py `obs_spec_of`): its lidar, rate and slots."""
        return cls(int(obs_spec["lidar_beams"]), math.radians(float(obs_spec["lidar_fov_deg"])),
                   float(obs_spec["lidar_range"]), float(obs_spec.get("lidar_offset", 0.0)),
                   float(obs_spec.get("planner_hz", 10.0)), int(obs_spec.get("moving_objects", 3)))

    @property
    def size(self) -> int:
        return self.slots * len(FEATURES)

    def reset(self) -> None:
        self.tracker.reset()

    def centroids(self, ranges: np.ndarray) -> np.ndarray:
        """Car-frame centroids (k, 2) of the scan's obstacle clusters (compiled: pwl/core/perception_kernel.py)."""
        r = np.asarray(ranges, dtype=float)
        if self._kernel is not None:
            return self._kernel(r, self._cos, self._sin, self.lidar_offset, self.range_max, self._dtheta,
                                self.gap_m, self.jump_m, self.extent_m)
        return self.centroids_numpy(r)

    def centroids_numpy(self, ranges: np.ndarray) -> np.ndarray:
        """`centroids` with `obstacle_beams` (the lattice planner's code; `PWL_JIT=0`)."""
        r = np.asarray(ranges, dtype=float)
        pts = np.column_stack([self.lidar_offset + r * self._cos, r * self._sin])
        hit = r < self.range_max * 0.999
        cluster, small = obstacle_beams(r, pts, hit, self.range_max, self._dtheta, self.gap_m, self.jump_m,
                                        self.extent_m)
        ids = cluster[small & hit]
        if not len(ids):
            return np.zeros((0, 2))
        P = pts[small & hit]
        uniq, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
        out = np.zeros((len(uniq), 2))
        np.add.at(out, inv, P)
        return out / counts[:, None]

    def __call__(self, ranges: np.ndarray, path: np.ndarray, v: float) -> np.ndarray:
        """The features for one scan, the car-frame horizon path (H, 2) and the car's own speed [m/s]."""
        path = np.asarray(path, dtype=float)
        c = self.centroids(ranges)
        e, slope = start_state(path)
        if len(c):
            s, l = self._frenet(c, path) if self._frenet is not None else frenet(c, path)[:2]
            sl = np.column_stack([s, l])
        else:
            sl = np.zeros((0, 2))
        tracks = self.tracker.update(sl, ego_advance(v, self.dt, e, slope, start_curvature(path)))
        out = np.zeros((self.slots, len(FEATURES)))
        order = sorted(tracks, key=lambda t: math.hypot(t.s, t.l))[: self.slots]
        for i, t in enumerate(order):
            out[i] = (1.0, t.s, t.l, t.vs, t.vl, float(t.moving))
        return out.ravel()
