"""The room beside a line: how far a car may move off it to each side with its footprint clear of the walls
(the opponents' lanes, blocks and box bumps, envs/opponents.py)."""
from __future__ import annotations

import math

import numpy as np

from pwl.core.planning import ReferencePath


class Room:
    """How far a car may move off a line to each side with its footprint clear of the walls by `margin`.

    Tabled every `ds` m of the line at lateral steps of `dl` m (the footprint headed along the line, the
    map's signed distance; `pwl.core.trackcheck.FootprintChecker`); `left(s)` / `right(s)` >= 0 are the
    largest clear offsets, 0 where the line itself is not clear."""

    def __init__(self, ref: ReferencePath, checker, margin: float, reach: float = 1.5, ds: float = 0.2,
                 dl: float = 0.02):
        self.ref, self.ds = ref, ds
        n = max(int(math.ceil(ref.length / ds)), 4)
        s = np.arange(n) * (ref.length / n)
        self.s = s
        pts = ref.sample(s)
        steps = np.arange(0.0, reach + 1e-9, dl)
        out = []
        for sign in (1.0, -1.0):
            off = sign * steps
            x = pts[:, None, 0] - off[None, :] * np.sin(pts[:, None, 3])
            y = pts[:, None, 1] + off[None, :] * np.cos(pts[:, None, 3])
            th = np.broadcast_to(pts[:, None, 3], x.shape)
            if checker is None:
                clear = np.ones(x.shape, bool)
            else:
                clear = (checker.clearance(np.column_stack([x.ravel(), y.ravel(), th.ravel()])) >= margin
                         ).reshape(x.shape)
            first_blocked = np.where(clear.all(axis=1), len(steps), np.argmin(clear, axis=1))
            out.append(np.where(first_blocked > 0, steps[np.maximum(first_blocked - 1, 0)], 0.0))
        self._left, self._right = out

    def _at(self, table: np.ndarray, s: np.ndarray) -> np.ndarray:
        i = np.floor(np.mod(s, self.ref.length) / (self.ref.length / len(self.s))).astype(int) % len(self.s)
        return np.minimum(table[i], table[(i + 1) % len(self.s)])

    def left(self, s) -> np.ndarray:
        return self._at(self._left, np.asarray(s, float))

    def right(self, s) -> np.ndarray:
        return self._at(self._right, np.asarray(s, float))


def dedupe(wp: np.ndarray) -> np.ndarray:
    """Waypoints without consecutive duplicates (a lane on the inside of a tight bend can fold)."""
    keep = np.ones(len(wp), bool)
    d = np.hypot(*(np.roll(wp[:, :2], -1, axis=0) - wp[:, :2]).T)
    keep[1:] = d[:-1] > 1e-6
    return wp[keep]
