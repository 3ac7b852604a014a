"""Moving boxes (`obstacles.motion: {kind: along | across, speed: [lo, hi]}`, issue 23).

The layout's boxes (random or named, placed as for static boxes: a random layout keeps its passable lane at
the start) each get a speed drawn from `speed` per episode and move every substep:

- `along`: along the raceline at that speed, at the lateral offset they were placed at (the track's
  direction of travel; a box slower than the ego is caught up with, like a slow car);
- `across`: back and forth along the raceline's normal at their station, between the walls: the box's
  footprint is kept `margin` m off the walls (the map's signed distance, `pwl.core.trackcheck`), and it turns
  round where it would come closer. Its first direction is drawn too.

Positions are computed at the planning steps and interpolated linearly between (the ego's queries meet the
boxes where they are at every substep; the clearances are computed from those positions). Draws come after
every other draw of the reset: the same starts, layouts and opponents as with static boxes.
"""
from __future__ import annotations

import math

import numpy as np

from pwl.core.planning import ReferencePath


class MovingBoxes:
    """The motion of a layout's boxes over one episode (see the module docstring)."""

    def __init__(self, kind: str, speed: tuple[float, float], margin: float = 0.05):
        self.kind, self.speed, self.margin = kind, speed, margin
        self.s = self.lat = self.v = self.dir = self.lo = self.hi = np.zeros(0)
        self._from = self._to = np.zeros((0, 2))

    def reset(self, rng: np.random.Generator, ref: ReferencePath, centres: np.ndarray, size, checker) -> None:
        """Each box's station, offset, speed and direction (and, across, its lateral range at its station)."""
        self.ref = ref
        c = np.asarray(centres, float).reshape(-1, 2)
        proj = [ref.project(p) for p in c]
        self.s = np.array([p[0] for p in proj])
        self.lat = np.array([p[2] for p in proj])
        self.v = rng.uniform(*self.speed, size=len(c))
        self.dir = np.where(rng.random(len(c)) < 0.5, -1.0, 1.0)
        if self.kind == "across":
            self.lo, self.hi = self._range(c, size, checker)
        self._from = self._to = self.centres()

    def _range(self, c: np.ndarray, size, checker) -> tuple[np.ndarray, np.ndarray]:
        """Per box, the lateral offsets (along its station's normal) where its footprint stays `margin` off the
        walls: the clear run of 2 cm steps around where it stands."""
        lo, hi = np.empty(len(c)), np.empty(len(c))
        hx, hy = 0.5 * float(size[0]), 0.5 * float(size[1])
        gx, gy = np.meshgrid(np.linspace(-hx, hx, 5), np.linspace(-hy, hy, 5))
        local = np.column_stack([gx.ravel(), gy.ravel()])
        steps = np.arange(-3.0, 3.0 + 1e-9, 0.02)
        for i, s in enumerate(self.s):
            x, y, _, th = self.ref.sample(np.array([s]))[0]
            nx, ny = -math.sin(th), math.cos(th)
            if checker is None:
                lo[i], hi[i] = -1.0, 1.0
                continue
            pts = (np.array([x, y])[None, None] + steps[:, None, None] * np.array([nx, ny])[None, None]
                   + local[None])
            clear = checker.field(pts.reshape(-1, 2)).reshape(len(steps), -1).min(axis=1) >= self.margin
            j = int(np.argmin(np.abs(steps - self.lat[i])))
            a = b = j
            while a > 0 and clear[a - 1]:
                a -= 1
            while b < len(steps) - 1 and clear[b + 1]:
                b += 1
            lo[i], hi[i] = steps[a], steps[b]
        return lo, hi

    def centres(self) -> np.ndarray:
        pts = self.ref.sample(self.s)
        return np.column_stack([pts[:, 0] - self.lat * np.sin(pts[:, 3]), pts[:, 1] + self.lat * np.cos(pts[:, 3])])

    def advance(self, t: float) -> None:
        """Once per planning step: the positions `t` s later (the substeps interpolate to them)."""
        self._from = self.centres()
        if self.kind == "along":
            self.s = self.s + self.v * t
        else:
            lat = self.lat + self.dir * self.v * t
            over, under = lat > self.hi, lat < self.lo  # turn round at the end of the range (reflected)
            lat = np.where(over, 2 * self.hi - lat, np.where(under, 2 * self.lo - lat, lat))
            self.dir = np.where(over, -1.0, np.where(under, 1.0, self.dir))
            self.lat = np.minimum(np.maximum(lat, self.lo), self.hi)
        self._to = self.centres()

    def at(self, f: float) -> np.ndarray:
        """The centres a fraction f in (0, 1] of the way through the planning step."""
        return self._from + f * (self._to - self._from)
