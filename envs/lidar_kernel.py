"""The lidar's beams against the scene, compiled: Chipmunk's own segment-query arithmetic, without the per-beam
call into pymunk (envs/lidar.py `Lidar.scan` uses it where the space holds only the walls, the boxes, the other
cars `World.add_lidar_mover` registered, and the car, which the beams never see).

A beam from a to b returns, as `cpSpaceSegmentQueryFirst` does, the smallest alpha in [0, 1) over the shapes it
hits, 1 where it hits none, and 0 for every beam when a lies on a wall or in a box (`cpShapeSegmentQuery`'s
point query first). Each shape's alpha is computed with the float operations of Chipmunk's
`cpSegmentShapeSegmentQuery` and `cpPolyShapeSegmentQuery` in their order (pymunk 7's Munk2D sources, radius
0), from the same data: a segment's transformed end points and its normal as pymunk holds them, a box's
planes (its hull's vertices and the normals `SetVerts` computes from them). Which shapes a beam tests is the
only difference: Chipmunk walks its spatial hash, this module a uniform grid of its own (cells listing the
segments that pass within a padding of them, walked cell by cell along the beam until the best hit lies before
the next cell); both test every shape the beam hits first, so the ranges are the same bit for bit
(tests/test_lidar_kernel.py: random scans in rooms, on skir and the held-out map, among boxes, moving boxes and
opponents' cars, against the pymunk queries). Moving boxes and cars are boxes whose planes `scan_alphas`
transforms to their bodies' poses first, with the transform `cpBodySetAngle` builds.
"""
from __future__ import annotations

import math
import sys

import numba
import numpy as np

CELL_M = 0.5  # the grid's cells
MAX_CELLS = 1_000_000
PAD_M = 1e-6  # a segment is listed in every cell it passes within this of (rounding in the walk)
SLACK = 1e-9  # the walk goes on until the best alpha is below the next cell's entry by this much

_TINY = sys.float_info.min  # CPFLOAT_MIN, in cpvnormalize


def _point(x: float, y: float) -> tuple[float, float]:
    """`cpTransformPoint` with the static body's transform (cos 0, sin 0, -sin 0, cos 0, 0, 0)."""
    return 1.0 * x + -0.0 * y + 0.0, 0.0 * x + 1.0 * y + 0.0


def _vect(x: float, y: float) -> tuple[float, float]:
    """`cpTransformVect` with the static body's transform."""
    return 1.0 * x + -0.0 * y, 0.0 * x + 1.0 * y


def segment_data(segments) -> np.ndarray:
    """(n, 6) ta.x, ta.y, tb.x, tb.y, tn.x, tn.y of pymunk Segments on the static body (radius 0)."""
    out = np.empty((len(segments), 6))
    for i, seg in enumerate(segments):
        out[i, 0:2] = _point(seg.a.x, seg.a.y)
        out[i, 2:4] = _point(seg.b.x, seg.b.y)
        out[i, 4:6] = _vect(seg.normal.x, seg.normal.y)
    return out


def poly_planes(poly, static: bool = True) -> np.ndarray:
    """(count, 4) v0.x, v0.y, n.x, n.y of a pymunk Poly (radius 0), as `SetVerts` makes them, then (on the
    static body) as `cpPolyShapeCacheData` transforms them; `static=False`: in the body's frame."""
    verts = [(v.x, v.y) for v in poly.get_vertices()]
    count = len(verts)
    out = np.empty((count, 4))
    for i in range(count):
        ax, ay = verts[(i - 1 + count) % count]
        bx, by = verts[i]
        vx, vy = by - ay, -(bx - ax)  # cpvrperp(cpvsub(b, a))
        inv = 1.0 / (math.sqrt(vx * vx + vy * vy) + _TINY)
        out[i, 0:2] = _point(bx, by) if static else (bx, by)
        out[i, 2:4] = _vect(vx * inv, vy * inv) if static else (vx * inv, vy * inv)
    return out


class SegmentGrid:
    """The wall segments by grid cell (CSR: `start`, `items`), each listed in every cell it passes within
    PAD_M of."""

    def __init__(self, segs: np.ndarray, cell: float = CELL_M):
        if len(segs):
            xy = np.concatenate([segs[:, 0:2], segs[:, 2:4]])
            lo, hi = xy.min(axis=0) - 1.0, xy.max(axis=0) + 1.0
        else:
            lo, hi = np.zeros(2), np.ones(2)
        span = hi - lo
        g = max(cell, math.sqrt(span[0] * span[1] / MAX_CELLS))
        self.g, self.ox, self.oy = g, float(lo[0]), float(lo[1])
        self.nx, self.ny = int(span[0] / g) + 1, int(span[1] / g) + 1
        half = 0.5 * g * math.sqrt(2.0) + PAD_M
        seg_of, cell_of = [], []
        for i, (ax, ay, bx, by, _, _) in enumerate(segs):
            c0, c1 = int((min(ax, bx) - half - self.ox) / g), int((max(ax, bx) + half - self.ox) / g)
            r0, r1 = int((min(ay, by) - half - self.oy) / g), int((max(ay, by) + half - self.oy) / g)
            rr, cc = np.mgrid[max(r0, 0):min(r1, self.ny - 1) + 1, max(c0, 0):min(c1, self.nx - 1) + 1]
            cx, cy = self.ox + (cc.ravel() + 0.5) * g, self.oy + (rr.ravel() + 0.5) * g
            dx, dy = bx - ax, by - ay
            length2 = dx * dx + dy * dy
            t = np.zeros_like(cx) if length2 == 0.0 else np.clip(((cx - ax) * dx + (cy - ay) * dy) / length2, 0, 1)
            near = np.hypot(cx - ax - t * dx, cy - ay - t * dy) <= half  # the segment meets the cell's circle
            cell_of.append((rr.ravel() * self.nx + cc.ravel())[near])
            seg_of.append(np.full(int(near.sum()), i))
        cell_of = np.concatenate(cell_of) if cell_of else np.zeros(0, np.int64)
        seg_of = np.concatenate(seg_of) if seg_of else np.zeros(0, np.int64)
        order = np.argsort(cell_of, kind="stable")
        self.start = np.zeros(self.nx * self.ny + 1, dtype=np.int32)
        np.cumsum(np.bincount(cell_of, minlength=self.nx * self.ny), out=self.start[1:])
        self.items = seg_of[order].astype(np.int32)


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _segment_alpha(s, ax, ay, bx, by):
    """`cpSegmentShapeSegmentQuery` (r = 0, r2 = 0): the hit's alpha, or 2.0 for none."""
    nx, ny = s[4], s[5]
    d = (s[0] - ax) * nx + (s[1] - ay) * ny
    fx, fy = (-nx, -ny) if d > 0.0 else (nx, ny)
    offx, offy = fx * 0.0 - ax, fy * 0.0 - ay  # cpvsub(cpvmult(flipped_n, r), a)
    sax, say = s[0] + offx, s[1] + offy
    sbx, sby = s[2] + offx, s[3] + offy
    dlx, dly = bx - ax, by - ay
    if (dlx * say - dly * sax) * (dlx * sby - dly * sbx) <= 0.0:
        d_offset = d + (-0.0 if d > 0.0 else 0.0)
        ad = -d_offset
        bd = (dlx * nx + dly * ny) - d_offset
        if ad * bd < 0.0:
            return ad / (ad - bd)
    return 2.0


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _poly_alpha(planes, first, count, ax, ay, bx, by):
    """`cpPolyShapeSegmentQuery` (r = 0, r2 = 0) of the box whose planes are rows first .. first + count - 1:
    the alpha of the last plane that takes the beam (as Chipmunk overwrites), or 2.0 for none."""
    alpha = 2.0
    for i in range(count):
        p = planes[first + i]
        nx, ny = p[2], p[3]
        an = ax * nx + ay * ny
        d = an - (p[0] * nx + p[1] * ny) - 0.0
        if d < 0.0:
            continue
        bn = bx * nx + by * ny
        if an - bn < 10e-6 and an - bn > -10e-6:
            continue
        t = d / (an - bn)
        if t < 0.0 or 1.0 < t:
            continue
        px, py = ax * (1.0 - t) + bx * t, ay * (1.0 - t) + by * t
        dt = nx * py - ny * px
        q = planes[first + (i - 1 + count) % count]
        dt_min = nx * q[1] - ny * q[0]
        dt_max = nx * p[1] - ny * p[0]
        if dt_min <= dt and dt <= dt_max:
            alpha = t
    return alpha


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _clamp01(f):
    """cpfclamp01: cpfmax(0, cpfmin(f, 1)) with C's comparisons (NaN gives 1)."""
    f = f if f < 1.0 else 1.0
    return 0.0 if 0.0 > f else f


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _on_segment(s, px, py):
    """`cpSegmentShapePointQuery`'s distance <= 0: p on the segment (cpClosetPointOnSegment)."""
    dx, dy = s[0] - s[2], s[1] - s[3]  # delta = a - b
    t = _clamp01((dx * (px - s[2]) + dy * (py - s[3])) / (dx * dx + dy * dy))
    cx, cy = s[2] + dx * t, s[3] + dy * t
    ex, ey = px - cx, py - cy
    return math.sqrt(ex * ex + ey * ey) <= 0.0


@numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _in_poly(planes, first, count, px, py):
    """`PolyPointQuery`'s distance <= 0 (r = 0): p inside the box or on its outline."""
    outside = False
    min_dist = math.inf
    v0 = planes[first + count - 1]
    for i in range(count):
        v1 = planes[first + i]
        if v1[2] * (px - v1[0]) + v1[3] * (py - v1[1]) > 0.0:
            outside = True
        dx, dy = v0[0] - v1[0], v0[1] - v1[1]  # cpClosetPointOnSegment(p, v0, v1)
        t = _clamp01((dx * (px - v1[0]) + dy * (py - v1[1])) / (dx * dx + dy * dy))
        cx, cy = v1[0] + dx * t, v1[1] + dy * t
        ex, ey = px - cx, py - cy
        dist = math.sqrt(ex * ex + ey * ey)
        if dist < min_dist:
            min_dist = dist
        v0 = v1
    return (not outside) or min_dist <= 0.0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def scan_alphas(ox, oy, ends, segs, start, items, gox, goy, g, gnx, gny, planes, box_first, box_count, stamp,
                base, local, poses, n_static, out):
    """out[j] = the first hit's alpha of the beam from (ox, oy) to ends[j] (module docstring). `stamp` (one per
    segment) marks the segments a beam has tested with base + j: `base` grows by the beams every scan."""
    n = ends.shape[0]
    # the moving boxes' planes (rows n_static on of `planes`) at their bodies' poses, as cpBodySetAngle's
    # transform (cos, sin, -sin, cos, x, y) and cpPolyShapeCacheData make them
    for b in range(poses.shape[0]):
        c, s = math.cos(poses[b, 2]), math.sin(poses[b, 2])
        x, y = poses[b, 0], poses[b, 1]
        for q in range(box_first[n_static + b], box_first[n_static + b] + box_count[n_static + b]):
            p = local[q - box_first[n_static]]
            planes[q, 0] = c * p[0] + -s * p[1] + x
            planes[q, 1] = s * p[0] + c * p[1] + y
            planes[q, 2] = c * p[2] + -s * p[3]
            planes[q, 3] = s * p[2] + c * p[3]
    # the origin on a wall or in a box: every beam's query answers 0 (the shape at the origin is tested first)
    c0, r0 = int(math.floor((ox - gox) / g)), int(math.floor((oy - goy) / g))
    inside = False
    if 0 <= c0 < gnx and 0 <= r0 < gny:
        cell = r0 * gnx + c0
        for q in range(start[cell], start[cell + 1]):
            if _on_segment(segs[items[q]], ox, oy):
                inside = True
    for b in range(box_first.shape[0]):
        if _in_poly(planes, box_first[b], box_count[b], ox, oy):
            inside = True
    if inside:
        for j in range(n):
            out[j] = 0.0
        return
    x_lo, y_lo = gox, goy
    x_hi, y_hi = gox + gnx * g, goy + gny * g
    for j in range(n):
        bx, by = ends[j, 0], ends[j, 1]
        best = 1.0
        for b in range(box_first.shape[0]):
            a = _poly_alpha(planes, box_first[b], box_count[b], ox, oy, bx, by)
            if a < best:
                best = a
        dx, dy = bx - ox, by - oy
        # the beam's part inside the grid (slabs), t in [t0, t1]
        t0, t1 = 0.0, 1.0
        if dx != 0.0:
            ta, tb = (x_lo - ox) / dx, (x_hi - ox) / dx
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        elif not (x_lo <= ox <= x_hi):
            t1 = -1.0
        if dy != 0.0:
            ta, tb = (y_lo - oy) / dy, (y_hi - oy) / dy
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        elif not (y_lo <= oy <= y_hi):
            t1 = -1.0
        if t0 <= t1 and t0 < best:
            px, py = ox + t0 * dx, oy + t0 * dy
            c = min(max(int(math.floor((px - gox) / g)), 0), gnx - 1)
            r = min(max(int(math.floor((py - goy) / g)), 0), gny - 1)
            step_c = 1 if dx > 0.0 else -1
            step_r = 1 if dy > 0.0 else -1
            if dx != 0.0:
                edge = gox + (c + (1 if dx > 0.0 else 0)) * g
                next_c, delta_c = (edge - ox) / dx, g / abs(dx)
            else:
                next_c, delta_c = math.inf, math.inf
            if dy != 0.0:
                edge = goy + (r + (1 if dy > 0.0 else 0)) * g
                next_r, delta_r = (edge - oy) / dy, g / abs(dy)
            else:
                next_r, delta_r = math.inf, math.inf
            while True:
                cell = r * gnx + c
                for q in range(start[cell], start[cell + 1]):
                    i = items[q]
                    if stamp[i] != base + j:
                        stamp[i] = base + j
                        a = _segment_alpha(segs[i], ox, oy, bx, by)
                        if a < best:
                            best = a
                t_next = min(next_c, next_r)
                if best < t_next - SLACK or t_next > t1:
                    break
                if next_c < next_r:
                    c += step_c
                    next_c += delta_c
                    if c < 0 or c >= gnx:
                        break
                else:
                    r += step_r
                    next_r += delta_r
                    if r < 0 or r >= gny:
                        break
        out[j] = best


class StaticScene:
    """The walls (a `SegmentGrid`), the static boxes and the moving boxes (other cars, moving obstacles) the
    beams of `Lidar.scan` meet, for `scan_alphas`."""

    def __init__(self, wall_shapes):
        self.segs = segment_data(wall_shapes)
        self.grid = SegmentGrid(self.segs)
        self._stamp = np.full(len(self.segs), -1, dtype=np.int64)
        self._base = 0
        self._static: list[np.ndarray] = []
        self._movers: list[np.ndarray] = []  # local planes (body frame) of each moving box
        self.poses = np.zeros((0, 3))
        self._pack()

    def set_boxes(self, polys) -> None:
        """The static boxes (pymunk Polys on the static body) the beams meet from now on."""
        self._static = [poly_planes(p) for p in polys]
        self._pack()

    def set_movers(self, polys) -> None:
        """The moving boxes (pymunk Polys on kinematic bodies, local vertices): their poses go in `poses`
        (rows x, y, angle, as the bodies were set) before each scan."""
        self._movers = [poly_planes(p, static=False) for p in polys]
        self.poses = np.zeros((len(polys), 3))
        self._pack()

    def _pack(self) -> None:
        planes = self._static + self._movers
        self._planes = np.concatenate(planes) if planes else np.zeros((0, 4))
        counts = np.array([len(p) for p in planes], dtype=np.int64)
        self._box_count = counts
        self._box_first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64) if len(counts) else counts
        self._local = np.concatenate(self._movers) if self._movers else np.zeros((0, 4))

    def alphas(self, ox: float, oy: float, ends: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out (beams,) = each beam's first-hit alpha from (ox, oy) to ends (beams, 2)."""
        g = self.grid
        scan_alphas(ox, oy, ends, self.segs, g.start, g.items, g.ox, g.oy, g.g, g.nx, g.ny, self._planes,
                    self._box_first, self._box_count, self._stamp, self._base, self._local, self.poses,
                    len(self._static), out)
        self._base += len(ends)
        return out
