"""The track between a centerline's widths (`bounds="csv"`): inside test, eq. 3 bounds by sampling."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from pwl.core.track import TrackError, check_loop
from pwl.raceline.geometry import ClosedCurve, chords, cross, smooth_closed


@dataclass
class Corridor:
    """The track as the optimiser sees it: a centerline, widths, and a clearance to keep.

    `base` is the (lightly smoothed) centerline at fine spacing, `w_right`/`w_left` the widths
    at its nodes and `clearance` the distance the line keeps from both edges. A point
    is inside when its signed offset d from the centerline (measured at its foot, the nearest
    centerline point) satisfies -(w_right - c) <= d <= w_left - c: the same test as projecting
    onto the centerline. Positions along the track are parameters u of `base` ("feet").
    """

    base: ClosedCurve
    w_right: np.ndarray
    w_left: np.ndarray
    clearance: float

    def at(self, values: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-node `values` linearly interpolated at centerline parameters u."""
        return np.interp(u, self.base.knots, np.append(values, values[0]))

    def feet(self, q: np.ndarray, guess: np.ndarray, reach: float = 3.0) -> np.ndarray:
        """Parameters of the centerline points nearest to `q` among those within +-`reach` m of
        `guess`, refined. Lines move continuously, so the search stays local and cannot jump to
        a neighbouring part of the track behind a thin wall."""
        K, period = len(self.base.pts), self.base.period
        _, cand = self._tree.query(q, k=min(8, K))  # nearest centerline nodes, closest first
        gap = np.abs(self.base.knots[cand] - np.mod(guess, period)[:, None])
        ok = np.minimum(gap, period - gap) <= reach
        first = np.argmax(ok, axis=1)
        nearest = cand[np.arange(len(q)), first]
        lost = ~ok.any(axis=1)  # none of the 8 is near the guess: search the window itself
        if lost.any():
            j = np.searchsorted(self.base.knots, np.mod(guess[lost], period), side="right") - 1
            w = int(np.ceil(reach / np.min(self.base.h)))
            idx = (j[:, None] + np.arange(-w, w + 1)[None, :]) % K
            d2 = np.sum((self.base.pts[idx] - q[lost][:, None, :]) ** 2, axis=-1)
            nearest[lost] = idx[np.arange(len(idx)), np.argmin(d2, axis=1)]
        return self.base.project(q, self.base.knots[nearest], iters=3)

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.base.pts)

    def offsets(self, q: np.ndarray, guess: np.ndarray):
        """Signed left offsets d of points `q`, their feet u and the centerline normals there."""
        u = self.feet(q, guess)
        normals = self.base.normals(u)
        return np.einsum("ij,ij->i", q - self.base(u), normals), u, normals

    def edge_distances(self, q: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance from points `q` to the nearer track edge, and their feet."""
        d, u, _ = self.offsets(q, guess)
        return np.minimum(self.at(self.w_left, u) - d, self.at(self.w_right, u) + d), u

    def excess(self, q: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far (m) points `q` come closer to an edge than the clearance, and their feet."""
        dist, u = self.edge_distances(q, guess)
        return np.maximum(0.0, self.clearance - dist), u

    def normal_bounds(self, pts: np.ndarray, normals: np.ndarray, feet: np.ndarray,
                      samples: int = 64, refine: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Shifts (lo, hi) along `normals` that keep `pts` inside (eq. 3), by sampling.

        Where the edges run straight and parallel to the centerline the answer is the offset
        arithmetic [-(w_right - c) - d, w_left - c - d] / cos(angle of the normal to the
        centerline's); each normal is sampled at `samples` points over twice that predicted
        interval with the exact inside test, the feasible stretch through the point (or nearest
        to it, if the point is outside) is taken and its ends are refined by bisection. Blunt,
        but robust where the centerline data are not (sharp corners, jagged widths), and as fine
        as needed in narrow passages.
        """
        d, u, nu = self.offsets(pts, feet)
        c = self.clearance
        cos = np.maximum(np.einsum("ij,ij->i", normals, nu), 0.3)
        lo_p = (-(self.at(self.w_right, u) - c) - d) / cos
        hi_p = (self.at(self.w_left, u) - c - d) / cos
        span = np.maximum(hi_p - lo_p, 1e-4)
        frac = np.linspace(-0.5, 1.5, samples)
        a = lo_p[:, None] + frac[None, :] * span[:, None]
        inside = self._inside(pts[:, None, :] + a[..., None] * normals[:, None, :], feet)
        if not np.all(np.any(inside, axis=1)):
            i = int(np.flatnonzero(~np.any(inside, axis=1))[0])
            raise TrackError(f"no room for the car at ({pts[i, 0]:.2f}, {pts[i, 1]:.2f}) m: the "
                             "track is narrower than the car plus margins")
        # The feasible sample nearest to a = 0, then the run of feasible samples around it.
        return feasible_run(a, inside, lambda mid: self._inside(pts + mid[:, None] * normals, feet),
                            refine)

    def _inside(self, q: np.ndarray, feet: np.ndarray, chunk: int = 20000) -> np.ndarray:
        """Exact inside test for points q (..., 2) whose feet are near `feet` (one per row)."""
        shape = q.shape[:-1]
        q2 = q.reshape(-1, 2)
        guess = np.broadcast_to(feet.reshape(-1, *([1] * (len(shape) - 1))), shape).ravel()
        out = np.concatenate([self.excess(q2[k:k + chunk], guess[k:k + chunk])[0] <= 0.0
                              for k in range(0, len(q2), chunk)])
        return out.reshape(shape)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right track edges as closed polylines (for plots), loops cut out."""
        n = self.base.normals(self.base.knots[:-1])
        window = int(np.ceil(2.0 * np.max(self.w_left + self.w_right) / np.min(self.base.h)))
        return (_cut_loops(self.base.pts + self.w_left[:, None] * n, window),
                _cut_loops(self.base.pts - self.w_right[:, None] * n, window))


def feasible_run(a: np.ndarray, inside: np.ndarray, test, refine: int = 8
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Ends (lo, hi) of the feasible run of shifts along each normal.

    `a` (m, k) are sampled shifts, `inside` (m, k) whether they are feasible; the run through the
    feasible sample nearest to a = 0 is taken and its ends are refined by `refine` bisections
    with `test(shifts (m,)) -> feasible (m,)`.
    """
    samples, rows = a.shape[1], np.arange(len(a))
    cols = np.arange(samples)[None, :]
    seed = np.argmin(np.where(inside, np.abs(a), np.inf), axis=1)[:, None]
    below = np.where(~inside & (cols < seed), cols, -1).max(axis=1)       # last outside below
    above = np.where(~inside & (cols > seed), cols, samples).min(axis=1)  # first outside above
    bounds = []
    for good, bad in ((below + 1, below), (above - 1, above)):
        a_in = a[rows, good]
        a_out = np.where((bad >= 0) & (bad < samples), a[rows, np.clip(bad, 0, samples - 1)], a_in)
        for _ in range(refine):
            mid = 0.5 * (a_in + a_out)
            ok = test(mid)
            a_in, a_out = np.where(ok, mid, a_in), np.where(ok, a_out, mid)
        bounds.append(a_in)
    return bounds[0], bounds[1]


def _cut_loops(poly: np.ndarray, window: int) -> np.ndarray:
    """Cut the loops ("swallowtails") out of a closed polyline, keeping its vertex count.

    Offsetting a curve inwards by more than its radius of curvature makes the offset cross
    itself; the part between the crossing segments i and i + k lies beyond the true edge. Its
    vertices are moved onto the crossing point.
    """
    K = len(poly)
    d = np.roll(poly, -1, axis=0) - poly
    hits = []
    for k in range(2, min(window, K // 2) + 1):
        a2, d2 = np.roll(poly, -k, axis=0), np.roll(d, -k, axis=0)
        den = cross(d, d2)
        with np.errstate(divide="ignore", invalid="ignore"):
            s, t = cross(a2 - poly, d2) / den, cross(a2 - poly, d) / den
        ok = (np.abs(den) > 1e-14) & (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
        hits += [(i, k, poly[i] + s[i] * d[i]) for i in np.flatnonzero(ok)]
    out = poly.copy()
    for i, k, point in sorted(hits, key=lambda h: -h[1]):  # widest loops first
        out[(i + 1 + np.arange(k)) % K] = point
    return out


def validate_centerline(centerline: np.ndarray, name: str = "centerline") -> np.ndarray:
    """(n, 4) `[x, y, w_right, w_left]` as floats, closing duplicate and exact consecutive repeats
    dropped; errors are clear (`name` is the file). A line that is no simple closed loop (too short,
    open, doubling back or crossing itself: `pwl.core.track.check_loop`) is refused: the corridor
    measures offsets at the nearest centerline point, which is ambiguous where the line crosses."""
    c = np.asarray(centerline, dtype=float)
    if c.ndim != 2 or c.shape[1] < 4:
        raise TrackError(f"{name} must be (n, 4) [x, y, w_tr_right, w_tr_left], got {c.shape}")
    c = c[:, :4]
    if not np.all(np.isfinite(c)):
        raise TrackError(f"{name} contains non-finite values")
    if np.any(c[:, 2:] <= 0):
        raise TrackError(f"{name}: track widths must be > 0")
    step = np.median(chords(c[:, :2]))
    while len(c) > 4 and np.hypot(*(c[-1, :2] - c[0, :2])) < 0.25 * step:
        c = c[:-1]  # closed files repeat the first point
    c = c[chords(c[:, :2]) > 1e-9 * max(step, 1e-9)]
    if len(c) < 4:
        raise TrackError(f"{name} needs at least 4 distinct points, got {len(c)}")
    check_loop(c[:, :2], name, crossing=True)
    return c


def build_corridor(centerline: np.ndarray, clearance: float, smoothing: float = 0.1,
                   spacing: float = 0.05) -> Corridor:
    """Corridor from a centerline `[x, y, w_right, w_left]`.

    The centerline is interpolated, resampled every `spacing` m and smoothed over `smoothing` m.
    Smoothing moves it sideways by a few cm, so the widths are corrected by that move (a point
    that ends up d to the left has its left edge d closer): the edges stay where the data put
    them, only the normals they are measured along get smoother.
    """
    c = validate_centerline(centerline)
    raw = ClosedCurve(c[:, :2])
    u, h = raw.resample(spacing)
    closed = np.vstack([c, c[:1]])
    w_right, w_left = (np.interp(u, raw.knots, closed[:, k]) for k in (2, 3))
    pts = raw(u)
    base = ClosedCurve(smooth_closed(pts, smoothing, h))
    d = np.einsum("ij,ij->i", pts - base.pts, base.normals(base.knots[:-1]))
    # Pixel-derived widths jump by a pixel from point to point; the running minimum over
    # +-`smoothing` keeps the bounds conservative and free of those jags.
    k = int(round(smoothing / h))
    erode = lambda w: np.min([np.roll(w, j) for j in range(-k, k + 1)], axis=0)  # noqa: E731
    return Corridor(base, erode(w_right - d), erode(w_left + d), float(clearance))


def check_width(corridor: Corridor, width_car: float, margin: float) -> None:
    """A track narrower than the car plus margins is an error, not a line through the wall."""
    width = corridor.w_right + corridor.w_left
    bad = np.flatnonzero(width < 2.0 * corridor.clearance)
    if len(bad):
        i = bad[np.argmin(width[bad])]
        x, y = corridor.base.pts[i]
        raise TrackError(
            f"track too narrow for the car at ({x:.2f}, {y:.2f}) m and along "
            f"{len(bad) / len(width):.0%} of the lap: width {width[i]:.3f} m < car width "
            f"{width_car:.3f} m + 2 x margin {margin:.3f} m")
