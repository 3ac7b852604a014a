"""The car footprint's exact distances: to a map's walls over many poses (`WallDistance`, the episode statistic
`min_wall_clearance_m`, built once per track by `envs/world.py`'s World), and to the boxes (`clearance_at`,
`box_clearance_along`, compiled with numba: the statistic `min_clearance_m`, `World.obstacle_clearance`), and between
two cars (`footprint_distance`: the ego and an opponent, envs/opponents.py)."""
from __future__ import annotations

import math

import numba
import numpy as np

from pwl.core.interfaces import VehicleParams


class WallDistance:
    """Exact distance from the car's footprint to the occupied cells of an occupancy grid, over many poses.

    A cell is the closed square it covers; the footprint is the `VehicleParams` box about the rear axle.
    `field` is the exact distance (pixels) from every pixel centre to the union of the occupied squares: the
    nearest point of a square to a point on the half-pixel lattice is on that lattice, so an exact Euclidean
    distance transform of the lattice (cells twice as fine, a node occupied if it lies on an occupied
    square) gives it. A lookup at the nearest centre bounds the distance at any point both ways (it is
    1-Lipschitz), and `min_clearance` runs a branch and bound over the poses: bounds from a disc about the
    body centre, then (for more than 64 poses left) from discs covering the footprint's slices, then the
    exact rectangle-to-square distance (`exact_min`) only for the poses whose lower bound is below the best
    upper bound (a few dozen per lap on skir). Built once per track (`World.min_wall_clearance`).
    """

    ROUNDS = ((0, 1), (16, 3), (64, 6))  # rounds of bounds: (when more poses than this are left, discs)

    def __init__(self, occ, vehicle: VehicleParams):
        import cv2

        occupied = np.asarray(occ.occupied, dtype=bool)
        rows, cols = occupied.shape
        if rows < 2 or cols < 2:  # free cells added above/right: the same distances, 2x2 samples at least
            occupied = np.pad(occupied, ((0, max(0, 2 - rows)), (0, max(0, 2 - cols))))
        self.occupied = occupied
        self.rows, self.cols = occupied.shape
        self.any = bool(occupied.any())
        self.res = float(occ.resolution)
        self.ox, self.oy, yaw = occ.origin
        self.yaw, self.cy, self.sy = float(yaw), math.cos(yaw), math.sin(yaw)
        nodes = np.zeros((2 * self.rows + 1, 2 * self.cols + 1), np.uint8)  # 1: free lattice node
        nodes[:] = 1
        for a in (0, 1, 2):
            for b in (0, 1, 2):
                nodes[a:a + 2 * self.rows:2, b:b + 2 * self.cols:2][occupied] = 0
        if self.any:
            lattice = cv2.distanceTransform(nodes, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # exact (Felzenszwalb)
            self.field = np.ascontiguousarray(lattice[1::2, 1::2], dtype=np.float64).ravel() * 0.5  # pixels
        else:
            self.field = np.full(self.rows * self.cols, np.inf)
        free = np.pad(~occupied, 1, constant_values=True)  # off the image counts as free
        boundary = occupied & (free[:-2, 1:-1] | free[2:, 1:-1] | free[1:-1, :-2] | free[1:-1, 2:])
        self.cells = np.flatnonzero(boundary)  # row-major indices, sorted
        # before[i]: how many boundary cells precede cell i (row-major): where cells from i on start in `cells`
        self.before = np.concatenate([[0], np.cumsum(boundary.ravel(), dtype=np.int32)]).astype(np.int32)
        self.cell_x, self.cell_y = self.cells % self.cols + 0.5, self.cells // self.cols + 0.5  # their centres
        p = vehicle
        front, rear = p.length - p.rear_overhang, p.rear_overhang
        self.half_len = 0.5 * (front + rear) / self.res  # pixels from here on
        self.half_w = 0.5 * p.width / self.res
        self.mid = 0.5 * (front - rear) / self.res  # body centre ahead of the rear axle
        self.radius = math.hypot(self.half_len, self.half_w)
        self.rounds = []  # (more than this many poses left, disc centres ahead of the body centre, their
        for more, discs in self.ROUNDS:  # radius covering the footprint's slices, the discs inside it)
            seg = 2.0 * self.half_len / discs
            off = seg * (np.arange(discs) + 0.5) - self.half_len
            self.rounds.append((more, off[:, None], math.hypot(0.5 * seg, self.half_w),
                                np.minimum(self.half_w, self.half_len - np.abs(off))[:, None]))
        self.inv_res = 1.0 / self.res
        self.wide_cells = 1.0 >= 2.0 * min(self.half_len, self.half_w)  # a cell as wide as the car (see exact)
        self._corner_u, self._corner_w = np.array([0.5, -0.5, -0.5, 0.5]), np.array([0.5, 0.5, -0.5, -0.5])

    def centres(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World poses (n, 3) [x, y, theta] -> body centres in pixels (col, row from the map's lower-left
        corner) and the heading's cos and sin in the map frame."""
        th = poses[:, 2] - self.yaw if self.yaw else poses[:, 2]
        c, s = np.cos(th), np.sin(th)
        if self.yaw:
            dx, dy = poses[:, 0] - self.ox, poses[:, 1] - self.oy
            x, y = self.cy * dx + self.sy * dy, self.cy * dy - self.sy * dx
        else:
            x, y = poses[:, 0] - self.ox, poses[:, 1] - self.oy
        return x * self.inv_res + self.mid * c, y * self.inv_res + self.mid * s, c, s

    def bounds(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds (pixels) of the distance from points (u, v) to the occupied squares: the
        nearest pixel centre's distance, minus and plus the point's distance to that centre."""
        j = np.minimum(np.maximum(u.astype(np.intp), 0), self.cols - 1)  # truncation: the floor where not clipped
        i = np.minimum(np.maximum(v.astype(np.intp), 0), self.rows - 1)
        e = self.field[i * self.cols + j]
        r = np.hypot(u - (j + 0.5), v - (i + 0.5))
        return e - r, e + r

    def exact_min(self, mx: np.ndarray, my: np.ndarray, c: np.ndarray, s: np.ndarray, within: float) -> float:
        """The smallest exact footprint-to-occupied-squares distance (pixels) over poses given by their body
        centres (mx, my) and headings (c, s), or `within` if no occupied square is nearer than that.

        Two convex polygons apart are nearest at a vertex of one of them: the car's corners to each square
        and each square's corners to the car, in closed form. Overlapping is 0: a cell narrower than the car
        cannot overlap it without a vertex of one inside the other (a corner distance 0); for cells as wide
        as the car a separating-axis test decides. Only boundary cells (occupied, beside a free cell or the
        image's edge) can be nearest, unless the footprint's centre lies on an occupied cell
        (`min_clearance` answers 0 for those first). The cells looked at: those meeting the footprint's
        bounding box grown by `within`, each row of it a run of the sorted cells (`before` counts them)."""
        cols = self.cols
        # each pose's window: the cells that can lie within `within` of its footprint, i.e. meet the footprint's
        # bounding box grown by `within` (half extents ex, ey about the centre), row by row
        ac, as_ = np.abs(c), np.abs(s)
        ex = self.half_len * ac + self.half_w * as_ + within
        ey = self.half_len * as_ + self.half_w * ac + within
        top = np.minimum(my + ey, self.rows - 1.0).astype(np.intp)
        bottom = np.maximum(my - ey, 0.0).astype(np.intp)
        per = np.maximum(top - bottom + 1, 0)  # rows in each window
        n = np.arange(len(mx)).repeat(per)
        ends = np.cumsum(per)
        rows = (np.arange(len(n)) + (bottom - ends + per).repeat(per)) * cols
        lo_col = np.minimum(np.maximum(mx - ex, 0.0), cols - 1.0).astype(np.intp)[n]
        hi_col = np.minimum(np.maximum(mx + ex, 0.0), cols - 1.0).astype(np.intp)[n]
        first = self.before[rows + lo_col]  # each row's run of the window's cells in `cells`
        count = self.before[rows + hi_col + 1] - first
        total = np.cumsum(count)
        if not len(total) or not total[-1]:
            return within
        if total[-1] > 400_000 and len(mx) > 1:  # in halves: a bounded memory
            h = len(mx) // 2
            within = self.exact_min(mx[:h], my[:h], c[:h], s[:h], within)
            return self.exact_min(mx[h:], my[h:], c[h:], s[h:], within)
        n = n.repeat(count)
        at = np.arange(total[-1]) + np.repeat(first - total + count, count)  # positions in `cells`
        dx = self.cell_x[at] - mx[n]  # square centre - car's centre
        dy = self.cell_y[at] - my[n]
        du, dw = c[n] * dx + s[n] * dy, c[n] * dy - s[n] * dx  # ... in the car frame
        a, b = self.half_len, self.half_w
        # only squares within `within` of the car's box grown by their half-diagonal can be nearer than that
        near = np.flatnonzero((np.abs(du) <= a + within + 0.7072) & (np.abs(dw) <= b + within + 0.7072))
        if not len(near):
            return within
        n, dx, dy, du, dw = n[near], dx[near, None], dy[near, None], du[near, None], dw[near, None]
        c, s = c[:, None], s[:, None]  # per pose, then per pair: the 4 corners' offsets (signs su, sw, halved)
        su, sw = self._corner_u, self._corner_w
        # each square's corners (dx + su, dy + sw) in the car frame, to the car (half sizes a, b)
        eu = np.maximum(np.abs(du + (c * su + s * sw)[n]) - a, 0.0)
        ew = np.maximum(np.abs(dw + (c * sw - s * su)[n]) - b, 0.0)
        # the car's corners (+-a, +-b in its frame) in the map frame, to each square (half size 1/2)
        qx = np.maximum(np.abs((c * (2 * a * su) - s * (2 * b * sw))[n] - dx) - 0.5, 0.0)
        qy = np.maximum(np.abs((s * (2 * a * su) + c * (2 * b * sw))[n] - dy) - 0.5, 0.0)
        d2 = np.minimum(eu * eu + ew * ew, qx * qx + qy * qy).min(axis=1)
        if self.wide_cells:
            ac, as_ = np.abs(c[n, 0]), np.abs(s[n, 0])
            ext = 0.5 * (ac + as_)  # a square's half extent along the car's axes
            d2[(np.abs(dx[:, 0]) < 0.5 + a * ac + b * as_) & (np.abs(dy[:, 0]) < 0.5 + a * as_ + b * ac)
               & (np.abs(du[:, 0]) < a + ext) & (np.abs(dw[:, 0]) < b + ext)] = 0.0  # no axis separates them
        return min(within, math.sqrt(float(d2.min())))

    def min_clearance(self, poses: np.ndarray) -> float:
        """The smallest footprint-to-wall distance (m) over the poses (n, 3) [x, y, theta]; inf with no
        occupied cell; 0 where the footprint touches or overlaps one."""
        if not self.any or not len(poses):
            return math.inf
        mx, my, c, s = self.centres(np.asarray(poses, dtype=np.float64).reshape(-1, 3))
        best = math.inf
        for more, off, radius, inner in self.rounds:
            if len(mx) <= more:
                continue
            if len(off) == 1:  # the body centre
                lo, hi = self.bounds(mx, my)
                if hi.min() <= 0.7072:  # a body centre within half a pixel's diagonal of a wall: on a cell?
                    x, y = mx[hi <= 0.7072], my[hi <= 0.7072]
                    on = (x >= 0) & (x < self.cols) & (y >= 0) & (y < self.rows)
                    if self.occupied.ravel()[y[on].astype(np.intp) * self.cols + x[on].astype(np.intp)].any():
                        return 0.0
            else:
                lo, hi = self.bounds((mx + c * off).ravel(), (my + s * off).ravel())
                lo, hi = lo.reshape(len(off), -1).min(axis=0), hi.reshape(len(off), -1)
            best = min(best, float((hi - inner).min()))
            keep = np.flatnonzero(lo < best + radius)
            mx, my, c, s = mx[keep], my[keep], c[keep], s[keep]
        if best <= 0.0:  # an upper bound at 0: the footprint reaches a wall
            return 0.0
        return self.exact_min(mx, my, c, s, best) * self.res


@numba.njit(cache=True, nogil=True)
def clearance_at(x, y, th, near, below, boxes, half_len, half_w, mid, hx, hy, car_radius, box_radius):
    """The smallest distance from the car footprint at (x, y, th) (half length and width about the body centre
    `mid` ahead of the rear axle) to the axis-aligned boxes (half sizes hx, hy) centred at `boxes` (m, 2),
    inf if none is near: a box whose bounding circle is farther than min(`near`, `below`) from the car's is
    skipped. Exact for boxes that do not overlap the car (0 if they touch): the distance of two convex polygons
    is attained at a vertex of one of them, and a point's distance to a box is closed-form in the box's frame.
    The smallest squared distance is kept and its root taken once (sqrt is monotone and correctly rounded)."""
    c, s = math.cos(th), math.sin(th)
    a, b = half_len, half_w
    mx, my = x + c * mid, y + s * mid  # body centre
    reach = (below if below < near else near) + car_radius + box_radius
    reach2 = reach * reach
    best = math.inf
    have_corners = False
    cx = np.empty(4)
    cy = np.empty(4)
    for j in range(boxes.shape[0]):
        ox, oy = boxes[j, 0], boxes[j, 1]
        dx, dy = ox - mx, oy - my
        if dx * dx + dy * dy > reach2:
            continue
        if not have_corners:  # the car's corners (a, b), (-a, b), (-a, -b), (a, -b)
            have_corners = True
            for q in range(4):
                u = a if q == 0 or q == 3 else -a
                v = b if q < 2 else -b
                cx[q], cy[q] = mx + c * u - s * v, my + s * u + c * v
        for q in range(4):  # car corners to the axis-aligned box
            ex, ey = abs(cx[q] - ox) - hx, abs(cy[q] - oy) - hy
            ex = ex if ex > 0.0 else 0.0
            ey = ey if ey > 0.0 else 0.0
            d2 = ex * ex + ey * ey
            if d2 < best:
                best = d2
        for q in range(4):  # box corners to the car, in its frame
            u = hx if q == 0 or q == 3 else -hx
            v = hy if q < 2 else -hy
            px, py = dx + u, dy + v
            ex, ey = abs(c * px + s * py) - a, abs(-s * px + c * py) - b
            ex = ex if ex > 0.0 else 0.0
            ey = ey if ey > 0.0 else 0.0
            d2 = ex * ex + ey * ey
            if d2 < best:
                best = d2
    return math.sqrt(best)


@numba.njit(cache=True, nogil=True)
def box_clearance_along(poses, count, boxes, lowest, near, pad, half_len, half_w, mid, hx, hy, car_radius,
                        box_radius):
    """`lowest` lowered by `clearance_at(near, below=running minimum)` at each of the first `count` rows (x, y,
    theta, ...) of `poses`, in order. A pose whose rear axle is farther than min(near, running minimum) + `pad`
    from every box centre is not visited (there `clearance_at` would skip every box and give inf)."""
    for k in range(count):
        x, y, th = poses[k, 0], poses[k, 1], poses[k, 2]
        gate = (near if near < lowest else lowest) + pad
        gate2 = gate * gate
        for j in range(boxes.shape[0]):
            dx, dy = boxes[j, 0] - x, boxes[j, 1] - y
            if dx * dx + dy * dy <= gate2:
                d = clearance_at(x, y, th, near, lowest, boxes, half_len, half_w, mid, hx, hy, car_radius,
                                 box_radius)
                lowest = d if d < lowest else lowest
                break
    return lowest


def footprint_distance(a, a_front: float, a_rear: float, a_half: float, b, b_front: float, b_rear: float,
                       b_half: float) -> float:
    """Distance (m) between two car footprints (rectangles about their rear axles at poses a, b): the
    smallest distance of a corner of one to the other, exact while they do not overlap (the distance of
    two convex polygons is attained at a vertex of one), 0 if a corner lies inside the other. Overlaps are
    the collision query's business (`Opponents.touching`)."""
    best = math.inf
    for (px, py, pth, pf, pr, ph), (qx, qy, qth, qf, qr, qh) in (
            ((*a, a_front, a_rear, a_half), (*b, b_front, b_rear, b_half)),
            ((*b, b_front, b_rear, b_half), (*a, a_front, a_rear, a_half))):
        c, s = math.cos(qth), math.sin(qth)
        cp, sp = math.cos(pth), math.sin(pth)
        mid = 0.5 * (qf - qr)
        for u, v in ((pf, ph), (-pr, ph), (-pr, -ph), (pf, -ph)):
            x, y = px + cp * u - sp * v - qx, py + sp * u + cp * v - qy
            lx, ly = c * x + s * y - mid, -s * x + c * y
            ex, ey = abs(lx) - 0.5 * (qf + qr), abs(ly) - qh
            d = math.hypot(max(ex, 0.0), max(ey, 0.0))
            best = min(best, d)
    return best
