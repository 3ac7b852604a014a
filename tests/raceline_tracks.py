"""Tracks and independent checks for the raceline tests (tests/test_raceline.py).

Every property there is checked with code here that does not share the optimiser's machinery:
curvature integrals from scipy's periodic B-splines, bounds by projecting onto the raw centerline
polyline and by the map's distance transform, closed forms for circles.

This module also holds the generator of the synthetic held-out track in assets/tracks/heldout/:
`python tests/raceline_tracks.py --write-heldout` rewrites it (deterministically).
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import CubicSpline, splev, splprep
from scipy.ndimage import gaussian_filter1d, map_coordinates
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pwl.core.track import read_centerline_csv, read_raceline_csv  # noqa: E402
from pwl import raceline as rl  # noqa: E402

SKIR = ROOT / "assets" / "tracks" / "skir"
HELDOUT = ROOT / "assets" / "tracks" / "heldout"


# --------------------------------------------------------------------------- held-out track


# The layout, driven counter-clockwise from the start/finish straight: ("s", length) straights
# (None = solved for so that the loop closes) and ("a", radius, degrees) arcs, + = left.
HELDOUT_LAYOUT = [("s", None), ("a", 2.8, 180), ("s", 2.0), ("a", 3.5, -80), ("s", None),
                  ("a", 3.0, 150), ("s", 2.5), ("a", 3.2, -100), ("a", 2.8, 120), ("s", 3.0),
                  ("a", 4.0, 40), ("a", 3.0, -60), ("a", 3.5, 110)]


def make_heldout_track(spacing: float = 0.1) -> np.ndarray:
    """The held-out track's centerline `[x, y, w_right, w_left]` every `spacing` m (~82 m).

    Straights and arcs (HELDOUT_LAYOUT, radii 2.8-4.5 m: a hairpin, S-bends, a kink and two
    straights), the two free straights solved so that the loop closes, curvature smoothed over
    1 m (no curvature jumps), the remaining closure gap (< 1 m) spread linearly over the lap.
    Widths vary slowly and differently on each side, 2.0-2.4 m in total, so that a swapped
    right/left convention shows. Start at (0, 0) halfway down the 18 m start/finish straight.
    """
    # Closure on the exact arcs: fixed displacement + free lengths * their directions = 0.
    theta, fixed, units = 0.0, np.zeros(2), []
    for seg in HELDOUT_LAYOUT:
        if seg[0] == "s":
            u = np.array([np.cos(theta), np.sin(theta)])
            if seg[1] is None:
                units.append(u)
            else:
                fixed += seg[1] * u
        else:
            radius, turn = seg[1], np.radians(seg[2])
            end = theta + turn
            chord = np.array([np.sin(end) - np.sin(theta), np.cos(theta) - np.cos(end)])
            fixed += np.sign(turn) * radius * chord
            theta = end
    free = list(np.linalg.solve(np.array(units).T, -fixed))
    start_straight = free[0]
    # Curvature profile on a fine grid, smoothed, integrated to heading and position.
    ds = 0.005
    kappa = []
    for seg in HELDOUT_LAYOUT:
        if seg[0] == "s":
            length = seg[1] if seg[1] is not None else free.pop(0)
            kappa.append(np.zeros(int(round(length / ds))))
        else:
            radius, turn = seg[1], np.radians(seg[2])
            kappa.append(np.full(int(round(radius * abs(turn) / ds)), np.sign(turn) / radius))
    kappa = np.concatenate(kappa)
    kappa *= 2.0 * np.pi / (kappa.sum() * ds)                     # exactly one turn
    kappa = gaussian_filter1d(kappa, 1.0 / ds, mode="wrap")
    heading = np.concatenate([[0.0], np.cumsum(kappa)[:-1] * ds])
    steps = np.column_stack([np.cos(heading), np.sin(heading)]) * ds
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)[:-1]])
    length = len(xy) * ds
    s = np.arange(len(xy)) * ds
    gap = xy[-1] + ds * np.array([np.cos(heading[-1]), np.sin(heading[-1])])
    xy -= np.outer(s / length, gap)
    w_left = 1.10 + 0.12 * np.sin(2 * np.pi * 2 * s / length + 0.4)
    w_right = 1.10 + 0.10 * np.cos(2 * np.pi * 3 * s / length + 1.0)
    # Start halfway down the start/finish straight, at the origin.
    track = np.roll(np.column_stack([xy, w_right, w_left]), -int(round(0.5 * start_straight / ds)),
                    axis=0)
    track[:, :2] -= track[0, :2]
    return track[::int(round(spacing / ds))]


def draw_track_map(centerline: np.ndarray, resolution: float = 0.05, pad: float = 1.5):
    """ROS map image (row 0 at the top; 254 free, 0 wall) and origin of a centerline track.

    A pixel is free when its centre's offset from the nearest centerline point lies within the
    widths + res/2, so the walls begin between w and w + res from the centerline. (Valid for
    smooth tracks whose parts are further apart than their widths, like this one.)
    """
    closed = np.vstack([centerline, centerline[:1]])
    curve = CubicSpline(np.arange(len(closed)), closed, bc_type="periodic")
    t = np.linspace(0, len(centerline), 20 * len(centerline), endpoint=False)
    p, d, w = curve(t)[:, :2], curve(t, 1)[:, :2], curve(t)[:, 2:]
    normal = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
    reach = w.max() + pad
    origin = np.floor((p.min(axis=0) - reach) / resolution) * resolution
    cols, rows = np.ceil((p.max(axis=0) - origin + reach) / resolution).astype(int)
    cc, rr = np.meshgrid(np.arange(cols), np.arange(rows))          # rr: rows from the bottom
    centres = origin + (np.column_stack([cc.ravel(), rr.ravel()]) + 0.5) * resolution
    _, j = cKDTree(p).query(centres)
    offset = np.einsum("ij,ij->i", centres - p[j], normal[j])
    free = (offset <= w[j, 1] + 0.5 * resolution) & (-offset <= w[j, 0] + 0.5 * resolution)
    img = np.where(free.reshape(rows, cols), 254, 0).astype(np.uint8)[::-1]  # row 0 at the top
    return img, (float(origin[0]), float(origin[1]))


def write_heldout_assets(directory: Path = HELDOUT) -> None:
    """(Re)write the held-out track's centerline, map and optimised raceline."""
    directory.mkdir(parents=True, exist_ok=True)
    centerline = make_heldout_track()
    np.savetxt(directory / "heldout_centerline.csv", centerline, fmt="%.4f", delimiter=",",
               header="x_m,y_m,w_tr_right_m,w_tr_left_m", comments="#")
    img, origin = draw_track_map(centerline)
    cv2.imwrite(str(directory / "heldout_map.png"), img)
    (directory / "heldout_map.yaml").write_text(
        "image: heldout_map.png\nmode: trinary\nresolution: 0.05\n"
        f"origin: [{origin[0]:.2f}, {origin[1]:.2f}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n")
    result = rl.optimize_raceline(read_centerline_csv(directory / "heldout_centerline.csv"))
    rl.write_raceline(directory / "heldout_raceline.csv", result, "heldout_centerline.csv")


# --------------------------------------------------------------------------- independent checks


def curvature_integral(xy: np.ndarray) -> float:
    """Integral of kappa^2 ds of the closed curve through `xy`: scipy periodic B-spline, dense."""
    closed = np.vstack([xy, xy[:1]])
    tck, _ = splprep(closed.T, s=0, per=True, quiet=2)
    u = np.linspace(0.0, 1.0, 40 * len(xy) + 1)
    (dx, dy), (ddx, ddy) = splev(u, tck, der=1), splev(u, tck, der=2)
    speed = np.hypot(dx, dy)
    f = ((dx * ddy - dy * ddx) / speed ** 3) ** 2 * speed
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(u)))


def centerline_clearance(xy: np.ndarray, centerline: np.ndarray) -> np.ndarray:
    """Distance to the nearer edge: nearest point on the raw centerline polyline, the signed
    offset from that segment, the widths interpolated along it."""
    a = centerline[:, :2]
    d = np.roll(a, -1, axis=0) - a
    rel = xy[:, None, :] - a[None]
    t = np.clip(np.einsum("ijk,jk->ij", rel, d) / np.sum(d * d, axis=1), 0.0, 1.0)
    dist = np.linalg.norm(rel - t[..., None] * d[None], axis=-1)
    j = np.argmin(dist, axis=1)
    i = np.arange(len(xy))
    side = np.sign(d[j, 0] * rel[i, j, 1] - d[j, 1] * rel[i, j, 0])
    offset, tt = side * dist[i, j], t[i, j]
    widths = centerline[:, 2:4]
    w = (1 - tt)[:, None] * widths[j] + tt[:, None] * np.roll(widths, -1, axis=0)[j]
    return np.minimum(w[:, 1] - offset, w[:, 0] + offset)


def map_clearance(xy: np.ndarray, occ) -> np.ndarray:
    """Distance to the nearest wall pixel's edge (distance transform, bilinear)."""
    dt = cv2.distanceTransform((~occ.occupied).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    px = occ.world_to_pixel(xy) - 0.5
    return map_coordinates(dt, [px[:, 1], px[:, 0]], order=1) * occ.resolution - 0.5 * occ.resolution


def body_clearance(wp: np.ndarray, occ, behind: float = 0.1249, ahead: float = 0.4551,
                   half_width: float = 0.155) -> np.ndarray:
    """Exact distance from the car's body (rectangle around the rear axle, VehicleParams) at
    waypoints `[x, y, v, theta, ...]` to the occupied pixels' squares (0 when they overlap):
    polygon-to-polygon distances to every wall pixel next to free space within 0.6 m (a pose
    whose reference point is in a wall is 0; beyond 0.25 m the result may be too large). Map
    yaw 0."""
    assert occ.origin[2] == 0.0
    res = occ.resolution
    walls = np.pad(occ.occupied, 1, constant_values=True)
    edge = walls[1:-1, 1:-1] & ~(walls[:-2, 1:-1] & walls[2:, 1:-1] & walls[1:-1, :-2] & walls[1:-1, 2:])
    rows, cols = np.nonzero(edge)
    centres = np.asarray(occ.origin[:2]) + (np.column_stack([cols, rows]) + 0.5) * res
    tree = cKDTree(centres)
    box = np.array([[-behind, -half_width], [ahead, -half_width], [ahead, half_width],
                    [-behind, half_width]])
    sq = 0.5 * res * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])

    def seg_dist(p, a, b):  # distances from points p (..., 2) to segments a-b (..., 2)
        d = b - a
        t = np.clip(np.sum((p - a) * d, -1) / np.sum(d * d, -1), 0, 1)
        return np.linalg.norm(p - a - t[..., None] * d, axis=-1)

    out = np.empty(len(wp))
    for i, (x, y, _, th) in enumerate(wp[:, :4]):
        c, s = np.cos(th), np.sin(th)
        rect = np.array([x, y]) + box @ np.array([[c, s], [-s, c]])
        near = centres[tree.query_ball_point([x + 0.165 * c, y + 0.165 * s], 0.6)]
        px = np.floor((np.array([x, y]) - occ.origin[:2]) / res).astype(int)
        if occ.occupied[px[1], px[0]] or not len(near):
            out[i] = 0.0 if occ.occupied[px[1], px[0]] else np.inf
            continue
        squares = near[:, None, :] + sq[None]                               # (k, 4, 2)
        # rectangle corners to square edges, square corners to rectangle edges
        d1 = seg_dist(rect[None, :, None, :], squares[:, None, :, :],
                      np.roll(squares, -1, axis=1)[:, None, :, :]).min(axis=(1, 2))
        d2 = seg_dist(squares[:, :, None, :], rect[None, None, :, :],
                      np.roll(rect, -1, axis=0)[None, None, :, :]).min(axis=(1, 2))
        local = (squares - rect[0]) @ np.array([[c, -s], [s, c]])            # in the car frame
        lx, ly = local[..., 0], local[..., 1]
        inside = (lx >= 0) & (lx <= behind + ahead) & (ly >= 0) & (ly <= 2 * half_width)
        rect_in_sq = np.all(np.abs(rect[None, :, :] - near[:, None, :]) <= 0.5 * res, axis=-1)
        overlap = inside.any(axis=1) | rect_in_sq.any(axis=1)
        out[i] = 0.0 if overlap.any() else min(d1.min(), d2.min())
    return out


def ring_map(radius: float, half_width: float, resolution: float = 0.01):
    """OccupancyMap of a circular track: free where a pixel centre lies within `half_width` of
    the circle of `radius` about the origin."""
    from pwl.core.track import OccupancyMap

    n = int(np.ceil(2 * (radius + half_width + 0.3) / resolution))
    origin = -0.5 * n * resolution
    cc, rr = np.meshgrid(np.arange(n), np.arange(n))
    r = np.hypot(origin + (cc + 0.5) * resolution, origin + (rr + 0.5) * resolution)
    return OccupancyMap(np.abs(r - radius) > half_width, resolution, (origin, origin, 0.0))


def assert_closed_and_c2(path: Path) -> np.ndarray:
    """The CSV repeats its first row last, and curvature runs on smoothly across the seam."""
    rows = read_raceline_csv(path)
    np.testing.assert_allclose(rows[-1, 1:], rows[0, 1:], atol=1e-6)
    kappa = rows[:-1, 4]
    step = np.abs(np.diff(np.append(kappa, kappa[0])))
    seam = step[-1]
    assert seam <= 3 * np.median(step) + 0.02, (seam, np.median(step))
    assert np.max(step) < 0.1  # no kinks anywhere at 0.2 m spacing
    return rows



def circle(radius: float, width: float, n: int = 400) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([radius * np.cos(t), radius * np.sin(t), np.full((n, 2), width)])


def rounded_rectangle(lx: float, ly: float, radius: float, width: float,
                      step: float = 0.05) -> np.ndarray:
    """CCW loop: straights of lx and ly joined by quarter circles of `radius`, half-width `width`."""
    pts = []
    centres = [(lx / 2, ly / 2), (-lx / 2, ly / 2), (-lx / 2, -ly / 2), (lx / 2, -ly / 2)]
    for k, (cx, cy) in enumerate(centres):
        a0 = k * np.pi / 2
        a = a0 + np.arange(0.0, np.pi / 2, step / radius)
        pts.append(np.column_stack([cx + radius * np.cos(a), cy + radius * np.sin(a)]))
        corner_end = np.array([cx - radius * np.sin(a0), cy + radius * np.cos(a0)])  # at a0 + 90°
        direction = np.array([np.cos(a0 + np.pi), np.sin(a0 + np.pi)])
        pts.append(corner_end + np.outer(np.arange(0.0, lx if k % 2 == 0 else ly, step), direction))
    xy = np.vstack(pts)
    return np.column_stack([xy, np.full((len(xy), 2), width)])


if __name__ == "__main__":
    if "--write-heldout" in sys.argv:
        write_heldout_assets()
        print(f"wrote {HELDOUT}")
    else:
        print(__doc__)
