"""The lidar: a planar scanner made of segment queries against the world's pymunk space (envs/world.py), and
the collision categories that say what it and the cars see."""
from __future__ import annotations

import math
from collections import deque
from itertools import repeat

import numpy as np
import pymunk

try:  # the C library behind pymunk's queries (see Lidar.scan); the public API is the fallback
    from pymunk._chipmunk import ffi as _ffi, lib as _cp
except ImportError:  # pragma: no cover
    _ffi = _cp = None

# Collision categories: the lidar and the car see the world and the opponent cars (envs/opponents.py), never
# the car itself.
CAT_WORLD = 0b001
CAT_CAR = 0b010
CAT_OPPONENT = 0b100
WORLD_FILTER = pymunk.ShapeFilter(categories=CAT_WORLD, mask=CAT_CAR)
CAR_FILTER = pymunk.ShapeFilter(categories=CAT_CAR, mask=CAT_WORLD | CAT_OPPONENT)
LIDAR_FILTER = pymunk.ShapeFilter(mask=CAT_WORLD | CAT_OPPONENT)


class Lidar:
    """A planar 2D lidar made of pymunk segment queries.

    Beam i of n points at -fov/2 + i * fov / (n - 1) from the car's heading (docs/design.md §4). Only
    the configured beams are cast. `scan` returns ranges; `points` the Cartesian hits in the car
    frame (paper eq. 1, S = T_p^c S_p).
    """

    def __init__(self, space: pymunk.Space, beams: int = 108, fov: float = math.radians(270.0),
                 max_range: float = 30.0, offset: float = 0.0):
        if beams < 1:
            raise ValueError(f"lidar needs at least one beam, got {beams}")
        self.space = space
        self.beams = int(beams)
        self.max_range = float(max_range)
        self.offset = float(offset)  # mounting point, metres ahead of the rear axle
        self.scene, self._scene_shapes, self._movers = None, -1, []  # `use_scene`
        self.angles = (np.linspace(-fov / 2, fov / 2, beams) if beams > 1 else np.zeros(1))
        self._angles = [float(a) for a in self.angles]
        if _cp is not None:
            # Every beam's query arguments live in C memory allocated once: the end points are written
            # by numpy in one go (a view of the cpVect array), the hits land in one cpSegmentQueryInfo
            # each, read back as a strided numpy view of their alphas. The per-beam Python work is then
            # the C call alone (no tuple -> struct conversions, no result objects).
            n = self.beams
            self._ends = _ffi.new(f"cpVect[{n}]")
            self._ends_xy = np.frombuffer(_ffi.buffer(self._ends), dtype=np.float64).reshape(n, 2)
            self._infos = _ffi.new(f"cpSegmentQueryInfo[{n}]")
            size, at = _ffi.sizeof("cpSegmentQueryInfo"), _ffi.offsetof("cpSegmentQueryInfo", "alpha")
            self._alphas = np.ndarray((n,), np.float64, np.frombuffer(_ffi.buffer(self._infos), np.uint8),
                                      offset=at, strides=(size,))
            self._beam_ends = [self._ends[i] for i in range(n)]
            self._beam_infos = [self._infos + i for i in range(n)]
            self._origin = _ffi.new("cpVect *")
            self._shift = np.zeros(2)
            self._filter = _ffi.new("cpShapeFilter *", {"group": LIDAR_FILTER.group,
                                                         "categories": LIDAR_FILTER.categories,
                                                         "mask": LIDAR_FILTER.mask})[0]

    def use_scene(self, scene, shapes: int, movers=()) -> None:
        """Scan with `scene` (envs/lidar_kernel.py `StaticScene`: the same ranges, compiled) while the space holds
        `shapes` shapes (the walls, the boxes, the scene's movers and the car); any other count scans with
        pymunk's queries. `movers`: an object per mover of the scene, whose `lidar_pose` is its body's pose."""
        self.scene, self._scene_shapes, self._movers = scene, shapes, list(movers)
        if not hasattr(self, "_scene_out"):
            self._scene_out = np.empty(self.beams)
            self._scene_ends = np.empty((self.beams, 2))

    def scan(self, x: float, y: float, theta: float) -> np.ndarray:
        """Ranges (beams,) in metres, `max_range` where nothing is hit."""
        ox, oy = x + self.offset * math.cos(theta), y + self.offset * math.sin(theta)
        r = self.max_range
        if self.scene is not None and len(self.space._shapes) == self._scene_shapes:
            ends = self._scene_ends  # the end points as below
            phi = self.angles + theta
            np.cos(phi, out=ends[:, 0])
            np.sin(phi, out=ends[:, 1])
            ends *= r
            ends[:, 0] += ox
            ends[:, 1] += oy
            if self._movers:
                poses = self.scene.poses
                for k, mover in enumerate(self._movers):
                    poses[k] = mover.lidar_pose
            return self.scene.alphas(ox, oy, ends, self._scene_out) * r
        for mover in self._movers:  # pymunk answers below: every body where its owner put it (Opponent.set_pose)
            if getattr(mover, "stale", False):
                mover.sync_index()
        if _cp is not None:
            # Chipmunk's own cpSpaceSegmentQueryFirst, as Space.segment_query_first calls it, minus the
            # wrapper's per-call conversions and result objects. It writes alpha = 1 when nothing is hit.
            # End points ox + r cos(theta + a), oy + r sin(theta + a): the same float operations as one
            # beam at a time (numpy's float64 cos/sin agree with math's here; tests/test_world_fast.py).
            ends, phi = self._ends_xy, self.angles + theta
            np.cos(phi, out=ends[:, 0])
            np.sin(phi, out=ends[:, 1])
            ends *= r
            o, shift = self._origin, self._shift
            shift[0], shift[1] = ox, oy
            ends += shift  # x + ox, y + oy
            o.x, o.y = ox, oy
            # one query per beam, through map (no Python loop body; consumed by a zero-length deque)
            deque(map(_cp.cpSpaceSegmentQueryFirst, repeat(self.space._space), repeat(o[0]), self._beam_ends,
                      repeat(0.0), repeat(self._filter), self._beam_infos), maxlen=0)
            return self._alphas * r
        origin = (ox, oy)
        out = []
        append = out.append
        query = self.space.segment_query_first
        for a in self._angles:
            phi = theta + a
            hit = query(origin, (ox + r * math.cos(phi), oy + r * math.sin(phi)), 0.0, LIDAR_FILTER)
            append(r if hit is None else hit.alpha * r)
        return np.array(out)

    def points(self, ranges: np.ndarray) -> np.ndarray:
        """Polar ranges -> Cartesian points (beams, 2) in the car (rear-axle) frame (paper eq. 1).

        S = T_p^c S_p: beam i with range r_i at angle a_i from the heading, from a scanner `offset` m
        ahead of the rear axle, is the point (offset + r_i cos a_i, r_i sin a_i).
        """
        return np.column_stack([self.offset + ranges * np.cos(self.angles), ranges * np.sin(self.angles)])
