"""Centerline and widths from a ROS map's free space, and the driving direction of a loop."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pwl.core.track import (OccupancyMap, TrackError, read_centerline_csv, read_raceline_csv,
                            waypoint_format)
from pwl.raceline.geometry import ClosedCurve, smooth_closed
from pwl.raceline.mapbounds import distance_transform


def loop_direction(xy: np.ndarray) -> str:
    """"ccw" or "cw": the turning sense of the closed polygon through `xy` in row order."""
    xy = np.asarray(xy, dtype=float)[:, :2]
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    return "ccw" if area > 0 else "cw"


def reverse_centerline(centerline: np.ndarray) -> np.ndarray:
    """The same centerline `[x, y, w_right, w_left]` driven the other way: rows reversed, sides swapped."""
    return np.asarray(centerline)[::-1][:, [0, 1, 3, 2]]


def direction_of_file(path: str | Path) -> str:
    """Driving direction of a centerline CSV (x, y, ...) or raceline CSV (s; x; y; ...)."""
    if waypoint_format(path) == "centerline":
        return loop_direction(read_centerline_csv(path)[:, :2])
    return loop_direction(read_raceline_csv(path)[:, 1:3])


def infer_direction(map_path: str | Path | None = None, like: str | Path | None = None
                    ) -> tuple[str, str]:
    """(direction, why) for a centerline traced from a map: from the row order of `like` (a
    raceline or centerline CSV), else of the map's sibling `<name>_raceline.csv` or
    `<name>_centerline.csv` (F1TENTH racetrack folders: `<name>_map.yaml`), else "ccw"."""
    candidates = [Path(like)] if like is not None else []
    if map_path is not None:
        stem = Path(map_path).stem
        name = stem[:-4] if stem.endswith("_map") else stem
        candidates += [Path(map_path).with_name(f"{name}_{kind}.csv") for kind in ("raceline", "centerline")]
    for path in candidates:
        if path.is_file():
            return direction_of_file(path), f"the row order of {path.name}"
    return "ccw", "the default (nothing to infer it from)"


def centerline_from_map(occ: OccupancyMap, spacing: float = 0.2, direction: str = "ccw",
                        smoothing: float = 0.25,
                        start: tuple[float, float] | None = None) -> np.ndarray:
    """Centerline `[x, y, w_right, w_left]` of the largest free loop of a ROS occupancy map.

    The loop is the free region (not touching the image border, so unknown space around a
    SLAM map does not count) that encloses an island; its largest hole is the inner wall, all
    other occupied space the outer wall. The centerline is where the distances to the two walls
    are equal, i.e. the cycle of the free space's skeleton that separates them (spurs and
    branches around small obstacles never appear, so nothing needs pruning). It is traced as the
    outline of the pixels nearer to the inner wall, smoothed over `smoothing` m and resampled
    every `spacing` m; the widths are the distance transforms to the two walls, less half a
    pixel diagonal (distances are to wall pixel centres). `direction` "ccw" or "cw" sets the
    driving direction; `start` (x, y) the first point.
    """
    import cv2
    from scipy.ndimage import map_coordinates

    if direction not in ("ccw", "cw"):
        raise ValueError(f"direction must be 'ccw' or 'cw', got {direction!r}")
    region, inner = _track_region(occ)
    outer = ~region & ~inner
    d_in, d_out = distance_transform(inner), distance_transform(outer)
    near_inner = (inner | (region & (d_in < d_out))).astype(np.uint8)
    n_lab, labels = cv2.connectedComponents(near_inner, connectivity=8)
    seed = np.argwhere(inner)[0]
    contours, _ = cv2.findContours((labels == labels[seed[0], seed[1]]).astype(np.uint8),
                                   cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    px = max(contours, key=len)[:, 0, :].astype(float)  # (col, row) of the outline pixels
    xy = occ.pixel_to_world(px[:, 0] + 0.5, px[:, 1] + 0.5)
    if loop_direction(xy) != direction:
        xy = xy[::-1]
    # Smooth the pixel staircase, then resample.
    fine = ClosedCurve(xy)
    u, h = fine.resample(occ.resolution)
    curve = ClosedCurve(smooth_closed(fine(u), smoothing, h))
    u, _ = curve.resample(spacing)
    pts = curve(u)
    if start is not None:
        pts = np.roll(pts, -int(np.argmin(np.hypot(*(pts - np.asarray(start, float)[:2]).T))), axis=0)

    def clearances(xy):  # distances to the inner and outer walls' pixel edges (bilinear)
        cr = occ.world_to_pixel(xy) - 0.5
        return [map_coordinates(d, [cr[:, 1], cr[:, 0]], order=1) * occ.resolution
                - 0.5 * np.sqrt(2.0) * occ.resolution for d in (d_in, d_out)]

    # The outline runs through pixel centres on the inner side of the equal-distance line:
    # move each point sideways by half the difference of its clearances (twice) to centre it.
    side = 1.0 if direction == "ccw" else -1.0  # +1: the inner wall is on the left
    for _ in range(2):
        to_inner, to_outer = clearances(pts)
        pts = pts + (side * 0.5 * (to_inner - to_outer))[:, None] * ClosedCurve(pts).normals(
            ClosedCurve(pts).knots[:-1])
    to_inner, to_outer = clearances(pts)
    w_left, w_right = (to_inner, to_outer) if direction == "ccw" else (to_outer, to_inner)
    if np.any(np.minimum(w_left, w_right) <= 0):
        raise TrackError("map: the free loop is too thin to trace a centerline")
    return np.column_stack([pts, w_right, w_left])


def _track_region(occ: OccupancyMap) -> tuple[np.ndarray, np.ndarray]:
    """(free loop, its inner wall) as boolean images: the largest free region enclosing a hole."""
    import cv2

    free = ~occ.occupied
    n, labels, stats, _ = cv2.connectedComponentsWithStats(free.astype(np.uint8), connectivity=8)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    order = sorted(range(1, n), key=lambda k: (k in border, -stats[k, cv2.CC_STAT_AREA]))
    for k in order:
        region = labels == k
        # Components of the complement (4-connected, the dual of the 8-connected region), with a
        # frame so that everything outside is one component: the others are holes.
        rest = np.pad(~region, 1, constant_values=True).astype(np.uint8)
        m, holes, hstats, _ = cv2.connectedComponentsWithStats(rest, connectivity=4)
        inner_labels = [j for j in range(1, m) if j != holes[0, 0]]
        if inner_labels:
            j = max(inner_labels, key=lambda j: hstats[j, cv2.CC_STAT_AREA])
            return region, (holes == j)[1:-1, 1:-1]
    raise TrackError("map: no free region encloses a wall (no closed loop to race on)")

