"""Bounds from a ROS map's free space (`bounds="map"`), and the car footprint's clearance to walls.

`FreeSpace` measures the distance from a point to the nearest wall with the map's distance
transform (bilinear, to the edge of the wall pixel); eq. 3's bounds are where that distance
drops below the clearance c = w_car/2 + margin, walking out along each node's normal from the
node in both directions (so the run stops at the first wall, never reaches the track part
behind it). `Footprint` is the car's body, a rectangle around the rear-axle reference point
(`RacelineOptions.footprint()`), posed along the line: in corners its front corners swing out
beyond the half-width, which the point clearance does not see. Its clearance is measured
exactly against the wall pixels' squares (nearest boundary pixels from a k-d tree) wherever the
distance transform says it is close.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from pwl.core.threads import usable_cores
from pwl.core.track import OccupancyMap, TrackError
from pwl.raceline.corridor import feasible_run


def cores() -> int:
    """The cores this process may run on (at most 8): the map lookups below split their points over them."""
    return max(1, min(8, usable_cores()))


_POOL: ThreadPoolExecutor | None = None
_SPLIT = 50_000  # points: below this one thread does the lookups
_IN_PART = threading.local()


def split_rows(fn, n: int, *arrays, per_row: int = 1):
    """fn(*arrays) row by row (arrays of `n` rows; fn returns one array, or a tuple of them, of as many rows),
    over the cores for many rows (n x per_row points): numpy, scipy's lookups and the k-d tree release the
    GIL, and every row's result depends on that row alone, so the result is the same bit for bit. Within a
    part (a nested call) it runs in the calling thread."""
    global _POOL
    k = cores()
    if n * per_row < _SPLIT or k == 1 or n < k or getattr(_IN_PART, "on", False):
        return fn(*arrays)
    if _POOL is None:
        _POOL = ThreadPoolExecutor(k)
    cuts = np.linspace(0, n, k + 1).astype(int)

    def run(i: int):
        _IN_PART.on = True
        try:
            return fn(*(a[cuts[i]:cuts[i + 1]] for a in arrays))
        finally:
            _IN_PART.on = False

    parts = list(_POOL.map(run, range(k)))
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate(p) for p in zip(*parts))
    return np.concatenate(parts)


def bilinear(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """`map_coordinates(image, [rows, cols], order=1)` (flat coordinate arrays), over the cores for many
    points (`split_rows`)."""
    return split_rows(lambda r, c: map_coordinates(image, [r, c], order=1), len(rows), rows, cols)


def distance_transform(occupied: np.ndarray) -> np.ndarray:
    """Distance (pixels) from every pixel centre to the nearest occupied pixel centre."""
    import cv2

    return cv2.distanceTransform((~occupied).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


class FreeSpace:
    """The map's free space as the optimiser sees it: distance to the walls everywhere."""

    def __init__(self, occ: OccupancyMap, clearance: float):
        self.occ, self.clearance = occ, float(clearance)
        self.dt = distance_transform(occ.occupied)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance (m) from points (..., 2) to the nearest wall pixel's edge (outside the image:
        wall). Exact for walls along the grid; up to 0.21 pixel too large diagonally."""
        cr = self.occ.world_to_pixel(xy) - 0.5
        d = bilinear(self.dt, cr[..., 1].ravel(), cr[..., 0].ravel())
        return (d * self.occ.resolution - 0.5 * self.occ.resolution).reshape(np.shape(xy)[:-1])

    def excess(self, q: np.ndarray, feet=None) -> tuple[np.ndarray, None]:
        """How far (m) points `q` come closer to a wall than the clearance."""
        return np.maximum(0.0, self.clearance - self.distance(q)), None

    def edge_distances(self, q: np.ndarray, feet=None) -> tuple[np.ndarray, None]:
        return self.distance(q), None

    def normal_bounds(self, pts: np.ndarray, normals: np.ndarray, feet=None,
                      refine: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Shifts (lo, hi) along `normals` keeping `pts` at least the clearance from the walls.

        Each normal is sampled every half pixel out to the widest free span of the map along
        the nodes (at most 6 m); the feasible run through the node (or the feasible sample
        nearest to it) is taken and its ends are refined by bisection.
        """
        res = self.occ.resolution
        reach = min(6.0, 2.0 * float(np.max(self.distance(pts))) + 4.0 * res)
        a = np.arange(-reach, reach + 0.25 * res, 0.5 * res)
        inside = self.distance(pts[:, None, :] + a[None, :, None] * normals[:, None, :]) >= self.clearance
        if not np.all(np.any(inside, axis=1)):
            i = int(np.flatnonzero(~np.any(inside, axis=1))[0])
            raise TrackError(f"no room for the car at ({pts[i, 0]:.2f}, {pts[i, 1]:.2f}) m: the "
                             "map's free space is narrower than the car plus margins")
        return feasible_run(np.broadcast_to(a, inside.shape), inside,
                            lambda mid: self.distance(pts + mid[:, None] * normals) >= self.clearance,
                            refine)

    # ----------------------------------------------------------------- exact distances

    @cached_property
    def _boundary(self) -> tuple[cKDTree, np.ndarray]:
        """k-d tree of the centres (pixel units) of wall pixels next to free space, and a frame
        of wall pixels just outside the image."""
        occ = np.pad(self.occ.occupied, 1, constant_values=True)
        free = ~occ
        near_free = np.zeros_like(occ)
        near_free[1:, :] |= free[:-1, :]
        near_free[:-1, :] |= free[1:, :]
        near_free[:, 1:] |= free[:, :-1]
        near_free[:, :-1] |= free[:, 1:]
        rows, cols = np.nonzero(occ & near_free)
        centres = np.column_stack([cols - 0.5, rows - 0.5])  # padded index -> pixel centre
        return cKDTree(centres), centres

    def walled(self, xy: np.ndarray) -> np.ndarray:
        """Whether points (..., 2) lie in a wall pixel or outside the image."""
        pc = np.floor(self.occ.world_to_pixel(xy)).astype(int)
        col, row = pc[..., 0], pc[..., 1]
        h, w = self.occ.shape
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.ones(col.shape, dtype=bool)
        out[inside] = self.occ.occupied[row[inside], col[inside]]
        return out

    def exact(self, xy: np.ndarray, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
        """Exact distance (m) from points (m, 2) to the union of the wall pixels' squares, and
        the unit direction (world) from each point to its nearest wall point. Points inside a
        wall pixel get distance 0."""
        return split_rows(lambda part: self._exact(part, k), len(xy), np.asarray(xy, dtype=float))

    def _exact(self, xy: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        tree, centres = self._boundary
        pc = self.occ.world_to_pixel(xy)
        _, idx = tree.query(pc, k=k)
        c = centres[idx]                                            # (m, k, 2)
        nearest = np.clip(pc[:, None, :], c - 0.5, c + 0.5)
        gap = nearest - pc[:, None, :]
        dist = np.hypot(gap[..., 0], gap[..., 1])
        j = np.argmin(dist, axis=1)
        rows = np.arange(len(pc))
        d, g = dist[rows, j], gap[rows, j]
        d = np.where(self.walled(xy), 0.0, d)
        yaw = self.occ.origin[2]
        cs, sn = np.cos(yaw), np.sin(yaw)
        world = np.column_stack([cs * g[:, 0] - sn * g[:, 1], sn * g[:, 0] + cs * g[:, 1]])
        world /= np.maximum(np.linalg.norm(world, axis=1, keepdims=True), 1e-12)
        return d * self.occ.resolution, world


@dataclass
class Intersection:
    """Bounds that satisfy several limits at once (`bounds="both"`: widths and free space)."""

    parts: list

    def normal_bounds(self, pts, normals, feet):
        los, his = zip(*(p.normal_bounds(pts, normals, feet) for p in self.parts))
        return np.max(los, axis=0), np.min(his, axis=0)

    def excess(self, q, feet):
        return np.max([p.excess(q, feet)[0] for p in self.parts], axis=0), None

    def edge_distances(self, q, feet):
        return np.min([p.edge_distances(q, feet)[0] for p in self.parts], axis=0), None


class Footprint:
    """The car's body posed along a line, and its clearance to the walls of a `FreeSpace`."""

    def __init__(self, free: FreeSpace, behind: float, ahead: float, half_width: float,
                 spacing: float = 0.02):
        self.free = free
        nx, ny = (int(np.ceil(v / spacing)) + 1 for v in (behind + ahead, 2 * half_width))
        xs, ys = np.linspace(-behind, ahead, nx), np.linspace(-half_width, half_width, ny)
        self.reach = float(np.hypot(max(behind, ahead), half_width))  # the farthest outline point
        self.outline = np.vstack([np.column_stack([xs, np.full(nx, -half_width)]),
                                  np.column_stack([xs, np.full(nx, half_width)]),
                                  np.column_stack([np.full(ny, -behind), ys]),
                                  np.column_stack([np.full(ny, ahead), ys])])
        step = 0.7 * free.occ.resolution  # < res / sqrt(2): every wall pixel inside holds one
        gx = np.linspace(-behind, ahead, int(np.ceil((behind + ahead) / step)) + 1)
        gy = np.linspace(-half_width, half_width, int(np.ceil(2 * half_width / step)) + 1)
        self.interior = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)

    def _approximate(self, xy: np.ndarray, theta: np.ndarray, near: float) -> tuple[np.ndarray, tuple | None]:
        """The distance transform's smallest value over the body outline at each pose, evaluated only where
        it can be below `near`: a pose whose reference point is farther from the walls than the body reaches
        (`reach`, the farthest outline point) + `near` + 3 pixels (more than the transform's error twice)
        gets that lower bound instead, unless the smallest value of all is among those poses (then every
        pose is evaluated). What the callers read (the poses below `near`, the smallest value) is the same
        as evaluating every pose. Also the outline it evaluated: (pose indices, placed points, their distances),
        None where no pose needed it."""
        slack = 3.0 * self.free.occ.resolution  # the interpolated transform is within 0.71 px of the distance
        bound = self.free.distance(xy) - self.reach
        maybe = bound < near + slack
        clear, outline = bound.copy(), None
        if maybe.any():
            pts, sub = self._outline_distances(xy[maybe], theta[maybe])
            clear[maybe] = sub.min(axis=1)
            outline = (np.flatnonzero(maybe), pts, sub)
        if maybe.all() or (maybe.any() and clear[maybe].min() < bound[~maybe].min() - slack):
            return clear, outline
        pts, sub = self._outline_distances(xy, theta)
        return sub.min(axis=1), (np.arange(len(xy)), pts, sub)

    def _outline_distances(self, xy: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The outline placed at the poses (m, points, 2) and the transform's distance at each point (m, points),
        over the cores for many poses (`split_rows`)."""
        def part(a, b):
            pts = self._place(self.outline, a, b)
            return pts, self.free.distance(pts)
        return split_rows(part, len(xy), xy, theta, per_row=len(self.outline))

    @staticmethod
    def _place(body: np.ndarray, xy: np.ndarray, theta: np.ndarray) -> np.ndarray:
        c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
        return np.stack([xy[:, None, 0] + c * body[:, 0] - s * body[:, 1],
                         xy[:, None, 1] + s * body[:, 0] + c * body[:, 1]], axis=-1)

    def clearance(self, xy: np.ndarray, theta: np.ndarray, near: float = 0.1
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Clearance (m) of the body at poses (xy, theta) to the walls, exact where the distance
        transform says it is below `near`, and the direction from the body to that wall point.
        A wall inside the body (or the body outside the map) is clearance 0."""
        clear, outline = self._approximate(xy, theta, near)
        direction = np.zeros((len(xy), 2))
        close = np.flatnonzero(clear < near)
        if len(close):
            # Exact distances only where the transform is within half a pixel of the pose's
            # smallest (it is off by less than that). The outline's points and distances as
            # `_approximate` computed them (a pose below `near` is one it evaluated: its bound is below too).
            evaluated, placed, distances = outline
            at = np.searchsorted(evaluated, close)
            pts, sub = placed[at], distances[at]
            rows, cols = np.nonzero(sub <= sub.min(axis=1, keepdims=True)
                                    + 0.5 * self.free.occ.resolution)
            d, w = self.free.exact(pts[rows, cols])
            full = np.full(sub.shape, np.inf)
            full[rows, cols] = d
            j = np.argmin(full, axis=1)
            clear[close] = full[np.arange(len(close)), j]
            dirs = np.zeros(sub.shape + (2,))
            dirs[rows, cols] = w
            direction[close] = dirs[np.arange(len(close)), j]
            inner = self._place(self.interior, xy[close], theta[close])
            hit = self.free.walled(inner)
            for row in np.flatnonzero(hit.any(axis=1)):
                clear[close[row]] = 0.0
                to_wall = inner[row][hit[row]].mean(axis=0) - xy[close[row]]
                direction[close[row]] = to_wall / max(np.linalg.norm(to_wall), 1e-12)
        return clear, direction

    def poses(self, curve, per_segment: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses along a `ClosedCurve` (per_segment per node interval) and their node index."""
        frac = np.arange(per_segment) / per_segment
        u = (curve.knots[:-1, None] + frac * curve.h[:, None]).ravel()
        theta = curve.heading_curvature(u)[0]
        node = np.repeat(np.arange(len(curve.h)), per_segment)
        node = np.where(np.tile(frac, len(curve.h)) >= 0.5, (node + 1) % len(curve.h), node)
        return curve(u), theta, node

    def node_limits(self, curve, normals: np.ndarray, alpha: np.ndarray, margin: float
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Caps (lo, hi) on the shifts that push the body `margin` off the walls where it is
        closer now (-inf / +inf elsewhere): node i moves away from the wall (the side its normal
        points to it) by the deficit + 2 mm."""
        xy, theta, node = self.poses(curve)
        clear, direction = self.clearance(xy, theta, near=margin + 0.05)
        lo, hi = np.full(len(alpha), -np.inf), np.full(len(alpha), np.inf)
        for j in np.flatnonzero(clear < margin + 5e-4):
            i = node[j]
            cos = float(direction[j] @ normals[i])
            shift = margin - clear[j] + 2e-3  # not / cos: pixel corners make cos noisy
            if cos > 0:   # wall on the left: cap the shift from above
                hi[i] = min(hi[i], alpha[i] - shift)
            else:
                lo[i] = max(lo[i], alpha[i] + shift)
        return lo, hi


def min_wall_distance(occ: OccupancyMap, xy: np.ndarray) -> float:
    """Smallest distance (m) from points to an occupied cell's edge, from the distance transform."""
    return float(np.min(FreeSpace(occ, 0.0).distance(np.asarray(xy, dtype=float))))


def footprint_clearance(occ: OccupancyMap | FreeSpace, xy: np.ndarray, theta: np.ndarray,
                        behind: float, ahead: float, half_width: float) -> tuple[float, int]:
    """Smallest clearance (m) of the car body to the walls at poses (xy, theta) (exact against
    the wall pixels' squares, body outline sampled every 1 cm, where below 0.3 m), and the index
    of the pose where it occurs."""
    free = occ if isinstance(occ, FreeSpace) else FreeSpace(occ, 0.0)
    fp = Footprint(free, behind, ahead, half_width, spacing=0.01)
    clear, _ = fp.clearance(np.asarray(xy, dtype=float), np.asarray(theta, dtype=float), near=0.3)
    i = int(np.argmin(clear))
    return float(clear[i]), i
