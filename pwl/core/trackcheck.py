"""Track checks: is a reference line drivable by the car on its map? (issue 10, item 1)

A line is refused (`TrackError`, one line saying where) when the map has no free space, when the
line leaves the map or runs through occupied cells, or when the car's footprint (the
`VehicleParams` box around the rear axle, heading along the line) comes closer than `margin` to
a wall anywhere along it. Distances come from a signed distance field of the occupancy grid:
positive in free space (to the nearest occupied cell's edge), negative inside walls. The
clearance of a pose is the minimum of that field over points spread over the footprint (its
outline and interior, at most `resolution` apart), i.e. the distance from the box to the walls
to within half a pixel.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pwl.core.interfaces import VehicleParams
from pwl.core.planning import ReferencePath
from pwl.core.track import OccupancyMap, Track, TrackError, warn_once

DEFAULT_MARGIN = 0.02  # m between the car's body and a wall, everywhere along the reference line
FIX_HINT = "python -m pwl.raceline CENTERLINE --map MAP -o OUT"


def signed_distance(occ: OccupancyMap) -> np.ndarray:
    """Signed distance (m) at each pixel centre: + to the nearest occupied cell's edge in free
    space, - to the nearest free cell's edge inside walls (rows from the bottom, like `occupied`)."""
    import cv2

    occupied = occ.occupied
    if occupied.all():
        return np.full(occupied.shape, -np.inf)
    if not occupied.any():
        return np.full(occupied.shape, np.inf)
    d_free = cv2.distanceTransform((~occupied).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_occ = cv2.distanceTransform(occupied.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return (np.where(occupied, -(d_occ - 0.5), d_free - 0.5) * occ.resolution).astype(np.float64)


@dataclass
class LineClearance:
    """Footprint clearance along a line: per sampled pose, arc length, pose and clearance (m)."""

    s: np.ndarray
    poses: np.ndarray  # (k, 3) x, y, theta
    clearance: np.ndarray
    outside: np.ndarray  # bool: reference point outside the map image

    @property
    def worst(self) -> int:
        return int(np.argmin(self.clearance))


class FootprintChecker:
    """Clearance of the car's footprint against an occupancy map (vectorised over poses)."""

    def __init__(self, occ: OccupancyMap, vehicle: VehicleParams = VehicleParams()):
        self.occ, self.vehicle = occ, vehicle
        self.sdf = signed_distance(occ)
        front, rear, hw = vehicle.length - vehicle.rear_overhang, vehicle.rear_overhang, vehicle.width / 2
        step = min(occ.resolution, 0.05)
        xs = np.linspace(-rear, front, max(int(np.ceil((front + rear) / step)) + 1, 2))
        ys = np.linspace(-hw, hw, max(int(np.ceil(2 * hw / step)) + 1, 2))
        X, Y = np.meshgrid(xs, ys)
        self.local = np.column_stack([X.ravel(), Y.ravel()])  # outline and interior, body frame
        # `is_clear`'s quick accept: the samples of `sdf` differ by at most one pixel per pixel along
        # rows and columns (an exact distance transform), so its bilinear interpolant is sqrt(2)-Lipschitz
        # and no footprint point lies deeper than `reach` below the value at the pose
        self.reach = float(np.hypot(self.local[:, 0], self.local[:, 1]).max())
        self._deep = np.sqrt(2.0) * self.reach
        self._finite = bool(np.isfinite(self.sdf).all())

    def field(self, xy: np.ndarray) -> np.ndarray:
        """Signed distance at world points (n, 2), bilinear; -inf outside the image."""
        from scipy.ndimage import map_coordinates

        cr = self.occ.world_to_pixel(np.asarray(xy, dtype=float).reshape(-1, 2)) - 0.5
        rows, cols = self.sdf.shape
        inside = (cr[:, 0] >= -0.5) & (cr[:, 0] <= cols - 0.5) & (cr[:, 1] >= -0.5) & (cr[:, 1] <= rows - 0.5)
        out = np.full(len(cr), -np.inf)
        if inside.any() and np.isfinite(self.sdf).all():
            out[inside] = map_coordinates(self.sdf, [cr[inside, 1], cr[inside, 0]], order=1, mode="nearest")
        elif inside.any():
            out[inside] = self.sdf.flat[0]
        return out

    def clearance(self, poses: np.ndarray) -> np.ndarray:
        """Footprint clearance (m) of each pose (k, 3) [x, y, theta]; negative = overlapping a wall."""
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        lx, ly = self.local[:, 0][None], self.local[:, 1][None]
        wx = poses[:, 0:1] + c * lx - s * ly
        wy = poses[:, 1:2] + s * lx + c * ly
        d = self.field(np.column_stack([wx.ravel(), wy.ravel()])).reshape(wx.shape)
        return d.min(axis=1)

    def is_clear(self, x: float, y: float, theta: float, margin: float = 0.0) -> bool:
        """clearance(pose) >= margin; a pose deep in free space is accepted from one lookup at the pose
        (the same answer, tests/test_track.py), the others by the whole footprint."""
        if self._finite:
            col, row = self.occ.world_to_pixel(np.array([x, y], dtype=float)) - 0.5  # pixel centres, as in `field`
            rows, cols = self.sdf.shape
            room = self.reach / self.occ.resolution + 2.0  # every footprint point inside the image
            if room <= col <= cols - 1 - room and room <= row <= rows - 1 - room:
                i, j = int(row), int(col)  # the bilinear value at the pose is >= its 4 samples' minimum
                if self.sdf[i:i + 2, j:j + 2].min() >= self._deep + margin:
                    return True
        return bool(self.clearance(np.array([[x, y, theta]]))[0] >= margin)

    def along(self, waypoints: np.ndarray, spacing: float = 0.1) -> LineClearance:
        """Clearance of poses every <= `spacing` m along a closed line (heading along the line)."""
        ref = ReferencePath(waypoints)
        s = np.linspace(0.0, ref.length, max(int(np.ceil(ref.length / spacing)), len(waypoints)), endpoint=False)
        pts = ref.sample(s)
        poses = np.column_stack([pts[:, 0], pts[:, 1], pts[:, 3]])
        outside = ~np.isfinite(self.field(poses[:, :2]))
        return LineClearance(s, poses, self.clearance(poses), outside)


def check_track(track: Track, vehicle: VehicleParams = VehicleParams(), margin: float = DEFAULT_MARGIN,
                checker: FootprintChecker | None = None) -> LineClearance | None:
    """Refuse (TrackError, one line) a track whose reference line the car cannot drive on its map.

    Returns the clearance profile (None for a track without a map: nothing to check against).
    """
    occ = track.occupancy
    if occ is None:
        return None
    where = Path(occ.path).name if occ.path is not None else "the map"
    line = Path(track.meta.get("path", "the reference line")).name
    if occ.occupied.all():
        raise TrackError(f"track {track.name}: {where} has no free space (every cell is occupied)")
    checker = checker or FootprintChecker(occ, vehicle)
    prof = checker.along(track.waypoints)
    if prof.outside.any():
        k = int(np.argmax(prof.outside))
        x0, y0, x1, y1 = occ.extent
        raise TrackError(f"track {track.name}: {line} leaves {where} at s={prof.s[k]:.1f} m "
                         f"(x={prof.poses[k, 0]:.2f}, y={prof.poses[k, 1]:.2f}; the map spans x {x0:.1f}..{x1:.1f}, "
                         f"y {y0:.1f}..{y1:.1f}) ({int(prof.outside.sum())} of {len(prof.s)} poses outside)")
    bad = prof.clearance < margin
    if bad.any():
        k = prof.worst
        c = prof.clearance[k]
        what = (f"{-c:.3f} m inside a wall" if c < 0 else f"{c:.3f} m from a wall (needs >= {margin:.3f} m)")
        raise TrackError(f"track {track.name}: {line} puts the car's footprint ({vehicle.width:.2f} x "
                         f"{vehicle.length:.2f} m) {what} at s={prof.s[k]:.1f} m (x={prof.poses[k, 0]:.2f}, "
                         f"y={prof.poses[k, 1]:.2f}; {int(bad.sum())} of {len(prof.s)} poses too close); "
                         f"make a line that fits the map: {FIX_HINT}")
    _warn_unknown(track, occ, prof, where, line)
    return prof


def _warn_unknown(track: Track, occ: OccupancyMap, prof: LineClearance, where: str, line: str) -> None:
    """A log warning when the line runs over unknown cells (a SLAM map's unexplored grey): they count
    as free, so a wall missing there is no wall for the car, the lidar or the checks above."""
    if occ.unknown is None or not occ.unknown.any():
        return
    cr = np.floor(occ.world_to_pixel(prof.poses[:, :2])).astype(int)
    rows, cols = occ.unknown.shape
    inside = (cr[:, 0] >= 0) & (cr[:, 0] < cols) & (cr[:, 1] >= 0) & (cr[:, 1] < rows)
    on = np.zeros(len(cr), dtype=bool)
    on[inside] = occ.unknown[cr[inside, 1], cr[inside, 0]]
    if on.any():
        k = int(np.argmax(on))
        warn_once(f"track {track.name}: {line} runs over unknown cells of {where} for {on.mean() * 100:.0f} % of "
                    f"its length (first at s={prof.s[k]:.1f} m, x={prof.poses[k, 0]:.2f}, y={prof.poses[k, 1]:.2f}); "
                    "they count as free: a wall missing there is missing for the car and its lidar")
