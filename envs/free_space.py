"""Substeps that certainly touch nothing: a lower bound of the distance to the walls, so that the env can skip
the world's exact queries where the car is far from everything (the hot loop's third part, envs/world.py).

`WallField` holds, on a grid over the walls' bounding box, a lower bound of the distance from any point of a
cell to the nearest wall segment. The segments are sampled every h/4 and every cell holding a sample is
marked; an exact Euclidean distance transform (OpenCV's, DIST_MASK_PRECISE) gives the distance D between the
centres of a cell and of the nearest marked cell. A point p in cell c and a wall point w then satisfy
|p - w| >= D - |p - c| - |w - m| >= D - h sqrt(2)/2 - (h/8 + h sqrt(2)/2), with m the centre of the cell of the
sample nearest w (within h/8 of w). The bound is stored in centimetres, rounded down, as uint8 (2.55 m and
beyond read as 2.55 m: still a lower bound), a byte per cell.

`clear_substeps` decides, for each substep of a planning step, whether the car's move there certainly meets no
wall and no box: the footprint at the substep's pose is covered by three discs along the body, and everything
`World.drive_car` queries for that substep (the footprint, and the convex hulls of footprints along the
sweep from the previous pose, rounded by at most (d + r turn) turn / 8) lies within `travel (1 + turn / 8)` of
that footprint, where travel = d + r |turn| bounds how far any body point moves (d: the rear axle's move, r: the
farthest body point from the axle; a point of the hull of two footprints is within the largest vertex move of
the later footprint). A substep is clear when every disc's centre is farther than the disc's radius plus that
reach plus 1 mm from the walls (the field) and from every box's bounding circle: then every query of that
substep finds nothing, and skipping it gives the same episode bit for bit (tests/test_free_space.py).
"""
from __future__ import annotations

import math

import numba
import numpy as np

CELL_M = 0.04  # the grid's cell; the bound gives up 1.54 cells (6.2 cm) against the exact distance
MAX_CELLS = 16_000_000  # a bigger bounding box gets coarser cells
PAD_M = 3.0  # the grid reaches this far past the walls' bounding box; beyond it nothing counts as clear
DISCS = 3  # discs covering the footprint along its length
EPS_M = 1e-3


class WallField:
    """The lower bound of the distance to the nearest wall segment, by cell (module docstring)."""

    def __init__(self, walls: list[np.ndarray], cell: float = CELL_M):
        import cv2

        pts = [np.asarray(w, dtype=float).reshape(-1, 2) for w in walls if len(w)]
        lo = np.min([p.min(axis=0) for p in pts], axis=0) - PAD_M if pts else np.zeros(2)
        hi = np.max([p.max(axis=0) for p in pts], axis=0) + PAD_M if pts else np.ones(2)
        span = hi - lo
        h = max(cell, math.sqrt(span[0] * span[1] / MAX_CELLS))
        self.h, self.ox, self.oy = h, float(lo[0]), float(lo[1])
        self.cols, self.rows = int(span[0] / h) + 1, int(span[1] / h) + 1
        free = np.ones((self.rows, self.cols), np.uint8)
        for p in pts:  # every closed polyline's segments, as World builds them
            a, b = p, np.roll(p, -1, axis=0)
            n = np.maximum(1, np.ceil(np.hypot(*(b - a).T) / (0.25 * h)).astype(int))
            t = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in n])
            seg = np.repeat(np.arange(len(a)), n + 1)
            xy = a[seg] + t[:, None] * (b[seg] - a[seg])
            col = np.floor((xy[:, 0] - self.ox) / h).astype(int)
            row = np.floor((xy[:, 1] - self.oy) / h).astype(int)
            free[row, col] = 0
        if pts:
            dist = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * h
            bound = dist - (math.sqrt(2.0) + 0.125) * h
        else:
            bound = np.full(free.shape, np.inf)
        self.cm = np.clip(np.floor(bound * 100.0), 0, 255).astype(np.uint8)

    @property
    def nbytes(self) -> int:
        return int(self.cm.nbytes)


@numba.njit(cache=True, nogil=True)
def clear_substeps(rows, n, px, py, pth, cm, ox, oy, inv_h, boxes, box_r, front, rear, half_w, reach, out, margin):
    """out[k] = whether substep k (pose rows[k, :3], after the pose before it) is certainly clear (module
    docstring); margin[k] = how far beyond the footprint at rows[k] its queries reach, travel (1 + turn / 8)
    + 1 mm; the count of clear substeps."""
    length = front + rear
    piece = length / DISCS
    rho = math.sqrt((0.5 * piece) ** 2 + half_w * half_w)
    rows_n, cols_n = cm.shape
    count = 0
    for k in range(n):
        x, y, th = rows[k, 0], rows[k, 1], rows[k, 2]
        dx, dy = x - px, y - py
        turn = th - pth
        turn = math.pi - (math.pi - turn) % (2.0 * math.pi)
        travel = math.sqrt(dx * dx + dy * dy) + reach * abs(turn)
        margin[k] = travel * (1.0 + abs(turn) / 8.0) + EPS_M
        need = rho + margin[k]
        c, s = math.cos(th), math.sin(th)
        ok = True
        for i in range(DISCS):
            a = -rear + (i + 0.5) * piece
            cx, cy = x + c * a, y + s * a
            col = int(math.floor((cx - ox) * inv_h))
            row = int(math.floor((cy - oy) * inv_h))
            if row < 0 or col < 0 or row >= rows_n or col >= cols_n or cm[row, col] * 0.01 <= need:
                ok = False
                break
            for j in range(boxes.shape[0]):
                bx, by = cx - boxes[j, 0], cy - boxes[j, 1]
                r = need + box_r
                if bx * bx + by * by <= r * r:
                    ok = False
                    break
            if not ok:
                break
        out[k] = ok
        count += ok
        px, py, pth = x, y, th
    return count
