r"""Minimum-curvature raceline (Heilmeier et al. 2019; paper eq. 2-3) with a speed profile.

Given a closed centerline with track widths, find the line through the track whose curvature is
smallest in the integral sense while the car (half-width + margin) stays inside the bounds, and
give it a friction-limited speed profile. Output: waypoints `[x, y, v, theta, kappa]` at even
arc-length spacing, written as the standard raceline CSV.

Reference line and eq. 3
------------------------
The centerline is smoothed over ~1 m (`start_smoothing`) and sampled every `step` m: nodes p_i
(i = 0..N-1, closed) with unit LEFT normals n_i. A raceline is r_i = p_i + alpha_i n_i (alpha > 0
= left, the offset convention of DESIGN.md §4), and eq. 3 reads

    alpha_lo_i <= alpha_i <= alpha_hi_i,

the shifts at which r_i comes within c = w_car/2 + margin of the right / left track edge. A point
is inside when its offset d from the (lightly smoothed) centerline, measured at its nearest
centerline point, satisfies -(w_right - c) <= d <= w_left - c; the bounds are found by sampling
that test along each normal. The reference is smoothed because shifts along normals only reach
within the local radius of curvature (neighbouring normals cross there); tight centerline
corners would wall off the corner-cutting lines. Shifts are also kept within 90 % of that radius.

Spline and curvature
--------------------
Through the r_i runs the closed C2 cubic spline with chord-length knot spacing
h_i = |r_{i+1} - r_i|. Its node second derivatives M_i solve the cyclic tridiagonal system
(x and y separately)

    h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1}
        = 6 (r_{i+1} - r_i) / h_i - 6 (r_i - r_{i-1}) / h_{i-1},        i.e.   A(h) M = B(h) r,

its first derivatives are D_i = (r_{i+1} - r_i)/h_i - h_i (2 M_i + M_{i+1})/6 and its node
curvature is kappa_i = (D_i x M_i) / |D_i|^3 (2-D cross product).

The QP (eq. 2)
--------------
Eq. 2 is minimised as the integral it stands for: J(alpha) = sum_i ds_i kappa_i^2 with
ds_i = (h_{i-1} + h_i)/2, i.e. the sum of squared residuals rho_i = sqrt(ds_i) kappa_i. Around
the current shifts alpha^k, rho and the spline rows are linearised in x = [alpha, M_x, M_y]
(Gauss-Newton; every dependence on alpha is kept: through r, the knots h, D and ds):

    rho ~= rho^k + J (x - x^k),          A (M_c - M_c^k) + Phi_c (alpha - alpha^k) = 0  (c = x, y),

and each step solves

    minimise    |rho^k + J (x - x^k)|^2 + lam sum_i ds_i (alpha_i - alpha_i^k)^2
    subject to  the linearised spline rows,
                max(alpha_lo, alpha^k - Delta) <= alpha <= min(alpha_hi, alpha^k + Delta),

written as 1/2 x'Qx + c'x with Q = 2 (J'J + lam W), c = 2 J'(rho^k - J x^k) - 2 lam W x^k,
W = diag(ds) on the alpha block.
It minimises the TRUE linearised sum kappa_i^2 ds_i. (TUM's `opt_min_curv`, the usual reference
implementation, builds its linear term for alpha'H alpha but hands H to a 1/2 alpha'H alpha
solver, doubling the linear term relative to the quadratic one; that is not copied here.) M
stays a variable tied by the sparse spline rows instead of being eliminated with the dense
inverse of A, so every matrix is banded (cyclic). `lam` is a small proximal term: it makes the
step unique where curvature does not depend on alpha (a rigid shift along a straight).

Heilmeier et al. linearise with h, D and ds frozen (`frozen_heading`). That model is biased
towards the inside of corners, which on hairpins around thin walls finds the better of the
local minima; the first `heilmeier_iters` steps use it, the rest the full model.

The QP is badly conditioned (curvature is a second derivative of alpha: the Hessian spans ~10
decades between zig-zags and long straights). OSQP's ADMM needs thousands of iterations for
millimetre accuracy on it (1500 nodes: 1600 iterations and 0.2 s leave 7 mm errors, eps 1e-8
takes 1.7 s), so the default solver is a Mehrotra predictor-corrector interior-point method on
the same sparse KKT system (~12 sparse LU factorisations, 0.12 s, 1e-6 m accurate);
`qp_solver="osqp"` solves the identical QP with OSQP.

Iteration: a step is kept when the re-splined line has a lower J, else the trust radius Delta
halves; stop when J changes by less than `tol` (relative). The bounds hold at the nodes; between
nodes the spline may bulge past them by millimetres, so the line is checked at 8 points per
segment and the bounds of offending nodes are tightened by the excess before re-solving.

Speed profile
-------------
v_i <= min(v_max, sqrt(a_lat_max / |kappa_i|)); a forward pass accelerates with what the friction
ellipse leaves, a_long_max sqrt(1 - (v^2 |kappa| / a_lat_max)^2), a backward pass brakes the same
way with a_brake_max. Both passes start at the slowest point of the lap, where the speed is known
to sit on its limit, and run once around the loop, so the profile closes over the seam.

Also here: `centerline_from_map` (centerline + widths from the free space of a ROS map),
`load_or_optimize` (cached raceline file for experiments), `bench_raceline`, and the CLI
`python -m pwl.raceline [CENTERLINE.csv] -o RACELINE.csv [--map MAP.yaml] [--plot out.png]`.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import CubicSpline
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from pwl.core.track import OccupancyMap, TrackError, load_map, read_centerline_csv, write_raceline_csv

# Bump when the algorithm changes so that cached racelines are recomputed.
ALGORITHM_VERSION = "mincurv-2"


@dataclass(frozen=True)
class RacelineOptions:
    """Everything that shapes the raceline (also the cache key of `load_or_optimize`)."""

    width_car: float = 0.31     # m, F1TENTH car width
    margin: float = 0.05        # m, extra clearance between the car's side and the track edge
    spacing: float = 0.2        # m, output waypoint spacing
    step: float = 0.2           # m, node spacing of the optimisation
    smoothing: float = 0.1      # m, smoothing of the input centerline (pixel zig-zags)
    start_smoothing: float = 1.0  # m, smoothing of the first line (see module docstring)
    max_iter: int = 40
    tol: float = 1e-4           # relative change of integral(kappa^2 ds) that ends the iteration
    heilmeier_iters: int = 3    # first iterations with Heilmeier's frozen-heading linearisation
    damping: float = 1e-4       # proximal weight lam (1/m^4)
    qp_solver: str = "ipm"      # "ipm" or "osqp"
    v_max: float = 8.0          # m/s
    a_lat_max: float = 6.0      # m/s^2
    a_long_max: float = 4.0     # m/s^2
    a_brake_max: float = 6.0    # m/s^2

    def __post_init__(self) -> None:
        for name in ("width_car", "spacing", "step", "v_max", "a_lat_max", "a_long_max", "a_brake_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"raceline option {name} must be > 0, got {getattr(self, name)}")
        for name in ("margin", "smoothing", "start_smoothing", "damping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"raceline option {name} must be >= 0, got {getattr(self, name)}")
        if self.qp_solver not in ("ipm", "osqp"):
            raise ValueError(f"raceline option qp_solver must be 'ipm' or 'osqp', "
                             f"got {self.qp_solver!r}")

    @property
    def clearance(self) -> float:
        """Distance the car's reference point keeps from either track edge."""
        return 0.5 * self.width_car + self.margin


# --------------------------------------------------------------------------- closed curves


def _chords(pts: np.ndarray) -> np.ndarray:
    """Lengths |p_{i+1} - p_i| of the closed polygon through `pts` (the closing chord last)."""
    return np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _left_normals(tangents: np.ndarray) -> np.ndarray:
    t = tangents / np.linalg.norm(tangents, axis=-1, keepdims=True)
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


class ClosedCurve:
    """The C2 periodic cubic spline through closed `pts` (n, 2), chord-length parameter u.

    Node i sits at u = knots[i]; u is close to (not exactly) arc length. It is the spline the
    QP models, evaluated between the nodes by scipy.
    """

    def __init__(self, pts: np.ndarray):
        self.pts = np.asarray(pts, dtype=float)
        self.h = _chords(self.pts)
        if np.min(self.h) <= 1e-9:
            raise TrackError("closed curve has repeated consecutive points")
        self.knots = np.concatenate([[0.0], np.cumsum(self.h)])
        self.period = float(self.knots[-1])
        self._spline = CubicSpline(self.knots, np.vstack([self.pts, self.pts[:1]]),
                                   bc_type="periodic")

    def __call__(self, u, nu: int = 0) -> np.ndarray:
        return self._spline(np.mod(u, self.period), nu)

    def heading_curvature(self, u) -> tuple[np.ndarray, np.ndarray]:
        d1, d2 = self(u, 1), self(u, 2)
        return np.arctan2(d1[..., 1], d1[..., 0]), _cross(d1, d2) / np.linalg.norm(d1, axis=-1) ** 3

    def node_curvature(self) -> np.ndarray:
        return self.heading_curvature(self.knots[:-1])[1]

    def normals(self, u) -> np.ndarray:
        return _left_normals(self(u, 1))

    def arc_length_table(self, per_segment: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Dense (u, s) samples over one lap; s by Simpson's rule on |r'(u)|."""
        frac = np.arange(per_segment) / per_segment
        u = np.append((self.knots[:-1, None] + frac * self.h[:, None]).ravel(), self.period)
        speed = lambda x: np.linalg.norm(self(x, 1), axis=-1)  # noqa: E731
        ds = np.diff(u) / 6.0 * (speed(u[:-1]) + 4.0 * speed(0.5 * (u[1:] + u[:-1])) + speed(u[1:]))
        return u, np.concatenate([[0.0], np.cumsum(ds)])

    @property
    def length(self) -> float:
        return float(self.arc_length_table()[1][-1])

    def resample(self, spacing: float) -> tuple[np.ndarray, float]:
        """Parameters of m points evenly spaced in arc length (u[0] = 0) and their spacing."""
        u_tab, s_tab = self.arc_length_table()
        m = max(8, int(round(s_tab[-1] / spacing)))
        return np.interp(np.arange(m) * (s_tab[-1] / m), s_tab, u_tab), s_tab[-1] / m

    def curvature_cost(self) -> float:
        """Integral of kappa^2 ds over one lap (trapezoid on a dense sampling of the spline)."""
        u, s = self.arc_length_table()
        k2 = self.heading_curvature(u)[1] ** 2
        return float(np.sum(0.5 * (k2[1:] + k2[:-1]) * np.diff(s)))

    def project(self, q: np.ndarray, u0: np.ndarray, iters: int = 6) -> np.ndarray:
        """Parameters of the feet of points `q` (m, 2) on the curve, Gauss-Newton from `u0`."""
        u = np.asarray(u0, dtype=float).copy()
        for _ in range(iters):
            d1 = self(u, 1)
            u += np.einsum("ij,ij->i", q - self(u), d1) / np.einsum("ij,ij->i", d1, d1)
        return np.mod(u, self.period)


# --------------------------------------------------------------------------- the corridor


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
        cols = np.arange(samples)[None, :]
        seed = np.argmin(np.where(inside, np.abs(a), np.inf), axis=1)[:, None]
        below = np.where(~inside & (cols < seed), cols, -1).max(axis=1)     # last outside below
        above = np.where(~inside & (cols > seed), cols, samples).min(axis=1)  # first outside above
        rows = np.arange(len(pts))
        bounds = []
        for good, bad in ((below + 1, below), (above - 1, above)):
            a_in = a[rows, good]
            a_out = np.where((bad >= 0) & (bad < samples), a[rows, np.clip(bad, 0, samples - 1)], a_in)
            for _ in range(refine):
                mid = 0.5 * (a_in + a_out)
                ok = self._inside(pts + mid[:, None] * normals, feet)
                a_in, a_out = np.where(ok, mid, a_in), np.where(ok, a_out, mid)
            bounds.append(a_in)
        return bounds[0], bounds[1]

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
        den = _cross(d, d2)
        with np.errstate(divide="ignore", invalid="ignore"):
            s, t = _cross(a2 - poly, d2) / den, _cross(a2 - poly, d) / den
        ok = (np.abs(den) > 1e-14) & (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
        hits += [(i, k, poly[i] + s[i] * d[i]) for i in np.flatnonzero(ok)]
    out = poly.copy()
    for i, k, point in sorted(hits, key=lambda h: -h[1]):  # widest loops first
        out[(i + 1 + np.arange(k)) % K] = point
    return out


# --------------------------------------------------------------------------- centerline input


def validate_centerline(centerline: np.ndarray) -> np.ndarray:
    """(n, 4) `[x, y, w_right, w_left]` as floats, closing duplicate dropped; errors are clear."""
    c = np.asarray(centerline, dtype=float)
    if c.ndim != 2 or c.shape[1] < 4:
        raise TrackError(f"centerline must be (n, 4) [x, y, w_tr_right, w_tr_left], got {c.shape}")
    c = c[:, :4]
    if not np.all(np.isfinite(c)):
        raise TrackError("centerline contains non-finite values")
    if np.any(c[:, 2:] <= 0):
        raise TrackError("centerline track widths must be > 0")
    step = np.median(_chords(c[:, :2]))
    while len(c) > 4 and np.hypot(*(c[-1, :2] - c[0, :2])) < 0.25 * step:
        c = c[:-1]  # closed files repeat the first point
    c = c[_chords(c[:, :2]) > 1e-9 * max(step, 1e-9)]
    if len(c) < 4:
        raise TrackError(f"centerline needs at least 4 distinct points, got {len(c)}")
    return c


def smooth_closed(pts: np.ndarray, length: float, spacing: float) -> np.ndarray:
    """Periodic Whittaker smoother: argmin |p - pts|^2 + lam |D2 p|^2 with lam = (length/spacing)^4.

    Removes wiggles shorter than about 2 pi `length` (pixel zig-zags) and keeps the point count
    and order; one banded sparse solve.
    """
    if length <= 0:
        return np.array(pts, dtype=float)
    one = np.ones(len(pts))
    D2 = _cyclic(one, -2.0 * one, one)
    lam = (length / spacing) ** 4
    return splu((sp.identity(len(pts), format="csc") + lam * (D2.T @ D2)).tocsc()).solve(pts)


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


# --------------------------------------------------------------------------- spline algebra


def _cyclic(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray) -> sp.csc_matrix:
    """Cyclic tridiagonal matrix: row i has lower[i] at i-1, diag[i] at i, upper[i] at i+1."""
    n = len(diag)
    i = np.arange(n)
    rows = np.concatenate([i, i, i])
    cols = np.concatenate([(i - 1) % n, i, (i + 1) % n])
    return sp.csc_matrix((np.concatenate([lower, diag, upper]), (rows, cols)), shape=(n, n))


def spline_system(h: np.ndarray) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """(A, B) with A M = B r for the node second derivatives of the closed spline (knots h)."""
    hp = np.roll(h, 1)  # h_{i-1}
    return _cyclic(hp, 2.0 * (hp + h), h), _cyclic(6.0 / hp, -6.0 / hp - 6.0 / h, 6.0 / h)


@dataclass
class NodeGeometry:
    """Spline quantities at the nodes of the closed spline through `pts` (chord knots)."""

    pts: np.ndarray
    h: np.ndarray
    M: np.ndarray       # second derivatives (n, 2)
    D: np.ndarray       # first derivatives (n, 2)
    kappa: np.ndarray
    ds: np.ndarray      # arc length per node, (h_{i-1} + h_i) / 2


def node_geometry(pts: np.ndarray) -> NodeGeometry:
    h = _chords(pts)
    A, B = spline_system(h)
    M = splu(A).solve(B @ pts)
    M_next = np.roll(M, -1, axis=0)
    D = (np.roll(pts, -1, axis=0) - pts) / h[:, None] - h[:, None] * (2.0 * M + M_next) / 6.0
    kappa = _cross(D, M) / np.linalg.norm(D, axis=1) ** 3
    return NodeGeometry(pts, h, M, D, kappa, 0.5 * (h + np.roll(h, 1)))


def _shift_prev(n: int) -> sp.csc_matrix:
    """(S v)_i = v_{i-1} (cyclic)."""
    return _cyclic(np.ones(n), np.zeros(n), np.zeros(n))


def residual_jacobians(g: NodeGeometry, normals: np.ndarray, frozen_heading: bool = False):
    """Linearisation of the spline rows and of the residuals rho_i = sqrt(ds_i) kappa_i.

    With r = p + diag(n) alpha, returns ([Phi_x, Phi_y], A, J_a, [J_x, J_y]) such that the
    spline rows, linearised at `g`, read A dM_c + Phi_c dalpha = 0 (c = x, y), and
    d rho = J_a dalpha + J_x dM_x + J_y dM_y. Everything that moves with
    alpha is included: the knot spacing h (chord lengths), the first derivatives D and the arc
    length weights ds. `frozen_heading` keeps only kappa's dependence on M with h, D and ds
    frozen: Heilmeier et al.'s linearisation.
    """
    n = len(g.h)
    h, M, D, r = g.h, g.M, g.D, g.pts
    A, B = spline_system(h)
    I, P = sp.identity(n, format="csc"), _shift_prev(n)
    nd = np.linalg.norm(D, axis=1)
    k_M = np.stack([-D[:, 1], D[:, 0]], axis=1) / nd[:, None] ** 3            # d kappa / d M_i
    k_D = (np.stack([M[:, 1], -M[:, 0]], axis=1) / nd[:, None] ** 3
           - 3.0 * (g.kappa / nd ** 2)[:, None] * D)                           # d kappa / d D_i
    sq = np.sqrt(g.ds)
    if frozen_heading:
        Phi = [-B @ sp.diags(normals[:, c]) for c in (0, 1)]
        J_a = sp.csc_matrix((n, n))
        J_m = [sp.diags(sq * k_M[:, c], format="csc") for c in (0, 1)]
        return Phi, A, J_a, J_m
    chord = (np.roll(r, -1, axis=0) - r) / h[:, None]                           # unit chords
    # dh_i = chord_i . (n_{i+1} dalpha_{i+1} - n_i dalpha_i)
    H = _cyclic(np.zeros(n), -np.einsum("ij,ij->i", chord, normals),
                np.einsum("ij,ij->i", chord, np.roll(normals, -1, axis=0)))
    M_prev, M_next = np.roll(M, 1, axis=0), np.roll(M, -1, axis=0)
    dr_prev = r - np.roll(r, 1, axis=0)
    F_hprev = M_prev + 2.0 * M - 6.0 * dr_prev / np.roll(h, 1)[:, None] ** 2   # d row_i / d h_{i-1}
    F_h = 2.0 * M + M_next + 6.0 * (np.roll(r, -1, axis=0) - r) / h[:, None] ** 2  # d row_i / d h_i
    E_r = _cyclic(np.zeros(n), -1.0 / h, 1.0 / h)                               # d D_i / d r
    E_M = _cyclic(np.zeros(n), -h / 3.0, -h / 6.0)                              # d D_i / d M
    D_h = chord / h[:, None] + (2.0 * M + M_next) / 6.0                        # -d D_i / d h_i
    Phi, J_a, J_m = [], sp.csc_matrix((n, n)), []
    for c in (0, 1):
        Nc = sp.diags(normals[:, c])
        Phi.append((sp.diags(F_hprev[:, c]) @ P + sp.diags(F_h[:, c])) @ H - B @ Nc)
        dD_da = E_r @ Nc - sp.diags(D_h[:, c]) @ H
        J_a = J_a + sp.diags(sq * k_D[:, c]) @ dD_da
        J_m.append((sp.diags(sq * k_M[:, c]) + sp.diags(sq * k_D[:, c]) @ E_M).tocsc())
    J_a = J_a + sp.diags(g.kappa / (4.0 * sq)) @ (P + I) @ H                    # through ds
    return [f.tocsc() for f in Phi], A, J_a.tocsc(), J_m


# --------------------------------------------------------------------------- the QP


@dataclass
class BoxQP:
    """minimise 1/2 x'Qx + c'x  subject to  E x = e,  lo <= x[:n] <= hi."""

    Q: sp.csc_matrix
    c: np.ndarray
    E: sp.csc_matrix
    e: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @property
    def n(self) -> int:
        return len(self.lo)


def linearised_qp(ref: np.ndarray, normals: np.ndarray, alpha: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, damping: float, frozen_heading: bool = False):
    """The QP of the module docstring around the line ref + alpha n; x = [alpha, M_x, M_y].

    Returns the QP, the node geometry at `alpha` and x at `alpha` (a start for the solver).
    """
    n = len(ref)
    g = node_geometry(ref + alpha[:, None] * normals)
    Phi, A, J_a, J_m = residual_jacobians(g, normals, frozen_heading)
    x_k = np.concatenate([alpha, g.M[:, 0], g.M[:, 1]])
    J = sp.hstack([J_a, J_m[0], J_m[1]], format="csc")
    rho0 = np.sqrt(g.ds) * g.kappa - J @ x_k                 # rho ~= rho0 + J x
    prox = np.concatenate([damping * g.ds, np.zeros(2 * n)])  # lam sum ds (alpha - alpha_k)^2
    Q = (2.0 * (J.T @ J + sp.diags(prox))).tocsc()
    c = 2.0 * (J.T @ rho0) - 2.0 * prox * x_k
    Z = sp.csc_matrix((n, n))
    E = sp.bmat([[Phi[0], A, Z], [Phi[1], Z, A]], format="csc")
    return BoxQP(Q, c, E, E @ x_k, lo, hi), g, x_k


def solve_ipm(qp: BoxQP, x0: np.ndarray | None = None, tol: float = 1e-9,
              max_iter: int = 80) -> np.ndarray:
    """Mehrotra predictor-corrector interior-point method; returns alpha = x[:n].

    Each iteration factorises the sparse KKT matrix [[Q + S'DS, E'], [E, 0]] (D = barrier
    curvature on alpha, S selects alpha) once and solves it twice (predictor, corrector).
    """
    n, nx, m = qp.n, qp.Q.shape[0], qp.E.shape[0]
    lo, hi = qp.lo, np.maximum(qp.hi, qp.lo + 1e-9)
    kkt = sp.bmat([[qp.Q, qp.E.T], [qp.E, None]], format="csc")
    x = np.zeros(nx) if x0 is None else np.array(x0, dtype=float)
    y = np.zeros(m)
    x[:n] = np.clip(x[:n], lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
    zl, zu = np.ones(n), np.ones(n)
    r_scale, p_scale = 1.0 + np.max(np.abs(qp.c)), 1.0 + np.max(np.abs(qp.e))
    for _ in range(max_iter):
        a = x[:n]
        sl, su = a - lo, hi - a
        rd = qp.Q @ x + qp.c + qp.E.T @ y
        rd[:n] += zu - zl
        rp = qp.E @ x - qp.e
        mu = (sl @ zl + su @ zu) / (2 * n)
        if np.max(np.abs(rd)) < tol * r_scale and np.max(np.abs(rp)) < tol * p_scale and mu < tol:
            break
        lu = splu((kkt + sp.diags(np.concatenate([zl / sl + zu / su, np.zeros(nx - n + m)]))).tocsc())

        def newton(cl, cu):  # complementarity targets: sl dzl + zl da = cl, su dzu - zu da = cu
            rhs = -np.concatenate([rd, rp])
            rhs[:n] += cl / sl - cu / su
            sol = lu.solve(rhs)
            da = sol[:n]
            return sol[:nx], sol[nx:], (cl - zl * da) / sl, (cu + zu * da) / su

        def longest(da, dzl, dzu):  # largest step in (0, 1] keeping slacks and duals positive
            t = 1.0
            for v, dv in ((sl, da), (su, -da), (zl, dzl), (zu, dzu)):
                neg = dv < 0
                if neg.any():
                    t = min(t, float(np.min(-v[neg] / dv[neg])))
            return t

        dx, _, dzl, dzu = newton(-sl * zl, -su * zu)                      # affine predictor
        t = longest(dx[:n], dzl, dzu)
        mu_aff = ((sl + t * dx[:n]) @ (zl + t * dzl) + (su - t * dx[:n]) @ (zu + t * dzu)) / (2 * n)
        sigma = (mu_aff / mu) ** 3
        da_aff = dx[:n]
        dx, dy, dzl, dzu = newton(sigma * mu - sl * zl - da_aff * dzl,   # centred corrector
                                  sigma * mu - su * zu + da_aff * dzu)
        t = min(1.0, 0.99 * longest(dx[:n], dzl, dzu))
        x, y, zl, zu = x + t * dx, y + t * dy, zl + t * dzl, zu + t * dzu
    else:
        raise TrackError("minimum-curvature QP: interior-point method did not converge")
    return np.clip(x[:n], qp.lo, qp.hi)


def solve_osqp(qp: BoxQP, x0: np.ndarray | None = None) -> np.ndarray:
    """The same QP with OSQP (slow to reach millimetre accuracy here; see module docstring)."""
    import osqp

    n, nx = qp.n, qp.Q.shape[0]
    S = sp.eye(n, nx, format="csc")
    solver = osqp.OSQP()
    solver.setup(sp.triu(qp.Q, format="csc"), qp.c, sp.vstack([qp.E, S], format="csc"),
                 np.concatenate([qp.e, qp.lo]), np.concatenate([qp.e, qp.hi]),
                 verbose=False, eps_abs=1e-8, eps_rel=1e-8, max_iter=400000, polishing=True)
    if x0 is not None:
        solver.warm_start(x=x0)
    res = solver.solve(raise_error=False)
    if res.info.status_val not in (1, 2):  # solved, solved inaccurate
        raise TrackError(f"minimum-curvature QP failed in OSQP: {res.info.status}")
    return np.clip(res.x[:n], qp.lo, qp.hi)


# --------------------------------------------------------------------------- iteration


@dataclass
class Reference:
    """The fixed line the shifts alpha are measured from: nodes, unit left normals, bounds."""

    pts: np.ndarray
    normals: np.ndarray
    feet: np.ndarray        # parameters of the nodes' feet on the corridor's centerline
    lo: np.ndarray
    hi: np.ndarray

    def line(self, alpha: np.ndarray) -> np.ndarray:
        return self.pts + alpha[:, None] * self.normals


def make_reference(corridor: Corridor, step: float, smoothing: float) -> Reference:
    """The centerline smoothed over `smoothing` m and sampled every `step` m, with eq. 3 bounds.

    Smoothness matters: shifts along normals only reach within the local radius of curvature
    (beyond it neighbouring normals cross and the line folds), so a centerline with tight
    corners would wall off the corner-cutting lines. The bounds also keep shifts within 90 % of
    that radius. The smoothed line may leave the corridor in places; the first QP brings it back.
    """
    curve = ClosedCurve(smooth_closed(corridor.base.pts, smoothing, float(np.mean(corridor.base.h))))
    u, _ = curve.resample(step)
    ref = ClosedCurve(curve(u))
    feet = corridor.feet(ref.pts, np.interp(u, curve.knots, corridor.base.knots))
    normals = ref.normals(ref.knots[:-1])
    lo, hi = corridor.normal_bounds(ref.pts, normals, feet)
    kappa = ref.node_curvature()
    with np.errstate(divide="ignore"):
        fold = 0.9 / np.abs(kappa)
    hi = np.where(kappa > 0, np.minimum(hi, fold), hi)
    lo = np.where(kappa < 0, np.maximum(lo, -fold), lo)
    return Reference(ref.pts, normals, feet, lo, np.maximum(hi, lo))


@dataclass
class LineSolution:
    alpha: np.ndarray
    iterations: int
    history: list = field(default_factory=list)  # (sum ds kappa^2, max |step|, accepted) per QP


def _trust_bounds(lo: np.ndarray, hi: np.ndarray, alpha: np.ndarray, radius: float):
    """[lo, hi] intersected with alpha +- radius; where alpha lies outside [lo, hi] by more than
    the radius (after the bounds were tightened), the interval collapses onto the move limit."""
    return np.clip(lo, alpha - radius, alpha + radius), np.clip(hi, alpha - radius, alpha + radius)


def improve(ref: Reference, alpha: np.ndarray, opts: RacelineOptions, frozen_heading: bool = False,
            max_iter: int | None = None, accept_first: bool = False) -> LineSolution:
    """Gauss-Newton iterations with a trust region on the shifts (see module docstring).

    A step is kept when it lowers the node quadrature sum ds_i kappa_i^2 of the re-splined line
    (Heilmeier steps, whose model is not the true gradient, are always kept, as are restoring
    steps when `accept_first`). Stops when the cost changes by less than `opts.tol` (relative)
    or no step longer than 0.1 mm helps.
    """
    solve = solve_ipm if opts.qp_solver == "ipm" else solve_osqp
    cost = _node_cost(ref.line(alpha))
    radius, history, it = np.inf, [], 0
    for it in range(1, (opts.max_iter if max_iter is None else max_iter) + 1):
        lo, hi = _trust_bounds(ref.lo, ref.hi, alpha, radius)
        qp, _, x_k = linearised_qp(ref.pts, ref.normals, alpha, lo, hi, opts.damping, frozen_heading)
        new = solve(qp, x_k)
        new_cost, step = _node_cost(ref.line(new)), float(np.max(np.abs(new - alpha)))
        accepted = new_cost <= cost or frozen_heading or (accept_first and it == 1)
        history.append((new_cost, step, accepted))
        if not accepted:
            radius = 0.5 * step  # the linearisation was too optimistic this far out
            if radius < 1e-4:
                break
            continue
        alpha, old, cost = new, cost, new_cost
        radius = 2.0 * radius
        if abs(old - cost) < opts.tol * cost or step < 1e-4:
            break
    return LineSolution(alpha, it, history)


def _node_cost(pts: np.ndarray) -> float:
    g = node_geometry(pts)
    return float(np.sum(g.ds * g.kappa ** 2))


def min_curvature_alpha(corridor: Corridor, ref: Reference, opts: RacelineOptions,
                        rounds: int = 3) -> LineSolution:
    """Heilmeier iterations, then Gauss-Newton; then, where the spline bulges past a bound
    between the nodes (checked at 8 points per segment), tighten those nodes' bounds by the
    excess (in `ref`, in place) and re-solve."""
    alpha, total, history = np.clip(np.zeros(len(ref.pts)), ref.lo, ref.hi), 0, []
    if opts.heilmeier_iters:
        sol = improve(ref, alpha, opts, frozen_heading=True, max_iter=opts.heilmeier_iters)
        alpha, total, history = sol.alpha, sol.iterations, sol.history
    restoring = False
    for _ in range(rounds + 1):
        sol = improve(ref, alpha, opts, accept_first=restoring)
        alpha, total, history = sol.alpha, total + sol.iterations, history + sol.history
        excess = segment_excess(corridor, ref, alpha)
        if np.max(excess) < 2e-4:
            break
        # A bulge in segment i is pulled in by both of its nodes, on the side it bulged to.
        bulge = np.maximum(excess, np.roll(excess, 1))
        tighten = np.where(bulge > 0, bulge + 5e-4, 0.0)
        side = np.sign(alpha - 0.5 * (ref.lo + ref.hi))
        ref.hi = np.where(side > 0, ref.hi - tighten, ref.hi)
        ref.lo = np.minimum(np.where(side <= 0, ref.lo + tighten, ref.lo), ref.hi)
        restoring = True
    return LineSolution(alpha, total, history)


def segment_excess(corridor: Corridor, ref: Reference, alpha: np.ndarray, per_segment: int = 8):
    """Largest bound excess (m) of the spline through ref + alpha n within each segment."""
    curve = ClosedCurve(ref.line(alpha))
    frac = np.arange(per_segment) / per_segment
    u = (curve.knots[:-1, None] + frac * curve.h[:, None]).ravel()
    feet = np.repeat(ref.feet, per_segment)
    return corridor.excess(curve(u), feet)[0].reshape(-1, per_segment).max(axis=1)


# --------------------------------------------------------------------------- speed profile


def speed_profile(kappa: np.ndarray, ds: float, v_max: float = 8.0, a_lat_max: float = 6.0,
                  a_long_max: float = 4.0, a_brake_max: float = 6.0
                  ) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-loop speeds v (m,), accelerations a (m,) and lap time for evenly spaced points.

    a[i] is the constant acceleration from point i to point i+1 (the last one closes the loop).
    """
    kappa = np.abs(np.asarray(kappa, dtype=float))
    with np.errstate(divide="ignore"):
        v_lim = np.minimum(v_max, np.sqrt(a_lat_max / np.maximum(kappa, 1e-12)))
    m = len(kappa)
    start = int(np.argmin(v_lim))  # the speed sits on its limit here: a safe seam for both passes

    def pass_(order: np.ndarray, a_max: float, cap: np.ndarray) -> np.ndarray:
        v = cap.copy()
        for prev, cur in zip(order[:-1], order[1:]):
            used = min(1.0, v[prev] ** 2 * kappa[prev] / a_lat_max)
            a = a_max * math.sqrt(1.0 - used * used)  # friction ellipse
            v[cur] = min(cap[cur], math.sqrt(v[prev] ** 2 + 2.0 * a * ds))
        return v

    order = np.roll(np.arange(m), -start)                      # start, start+1, ..., start-1
    v = pass_(np.append(order, start), a_long_max, v_lim)                  # accelerate forwards
    v = pass_(np.concatenate([[start], order[::-1]]), a_brake_max, v)      # brake, backwards
    v_next = np.roll(v, -1)
    accel = (v_next ** 2 - v ** 2) / (2.0 * ds)
    lap_time = float(np.sum(2.0 * ds / (v + v_next)))
    return v, accel, lap_time


# --------------------------------------------------------------------------- the raceline


@dataclass
class RacelineResult:
    """An optimised raceline and how it came about."""

    waypoints: np.ndarray       # (m, 5) [x, y, v, theta, kappa] every ~`spacing` m, open loop
    accel: np.ndarray           # (m,) acceleration from waypoint i to i+1 (m/s^2)
    alpha: np.ndarray           # shifts of the reference nodes (m, + = left)
    reference: Reference
    corridor: Corridor
    options: RacelineOptions
    length: float               # m
    lap_time: float             # s
    cost_centerline: float      # integral kappa^2 ds of the (lightly smoothed) centerline, 1/m
    cost_raceline: float        # the same for the raceline
    max_abs_kappa: float        # 1/m
    min_edge_distance: float    # m, smallest distance from the line to a track edge (>= clearance)
    iterations: int
    runtime: float              # s

    def summary(self) -> dict:
        """The scalar results (plain floats and ints, JSON-ready)."""
        return dict(length_m=float(self.length), lap_time_s=float(self.lap_time),
                    cost_centerline=float(self.cost_centerline),
                    cost_raceline=float(self.cost_raceline),
                    max_abs_kappa=float(self.max_abs_kappa),
                    min_edge_distance_m=float(self.min_edge_distance),
                    clearance_m=float(self.options.clearance), iterations=int(self.iterations),
                    runtime_s=float(self.runtime), points=len(self.waypoints))


def optimize_raceline(centerline: np.ndarray, **options) -> RacelineResult:
    """Minimum-curvature raceline with speed profile for a centerline `[x, y, w_right, w_left]`.

    `options` are the fields of `RacelineOptions` (width_car, margin, spacing, step, v_max,
    a_lat_max, ...). The widths are measured to the right and left when driving in row order,
    which is also the driving direction of the raceline; its first waypoint lies abreast of the
    centerline's first point. Raises TrackError when the track is too narrow for the car plus
    margins (anywhere), ValueError for a bad option.
    """
    t0 = time.perf_counter()
    opts = RacelineOptions(**options)
    corridor = build_corridor(centerline, opts.clearance, opts.smoothing)
    check_width(corridor, opts.width_car, opts.margin)
    ref = make_reference(corridor, opts.step, opts.start_smoothing)
    sol = min_curvature_alpha(corridor, ref, opts)
    curve = ClosedCurve(ref.line(sol.alpha))
    u, ds = curve.resample(opts.spacing)
    theta, kappa = curve.heading_curvature(u)
    v, accel, lap_time = speed_profile(kappa, ds, opts.v_max, opts.a_lat_max, opts.a_long_max,
                                       opts.a_brake_max)
    xy = curve(u)
    # Feet of the output points: those of the reference nodes they lie between.
    unwrapped = np.unwrap(ref.feet, period=corridor.base.period)
    guess = np.interp(u, curve.knots, np.append(unwrapped, unwrapped[0] + corridor.base.period))
    dist, _ = corridor.edge_distances(xy, guess)
    return RacelineResult(
        waypoints=np.column_stack([xy, v, theta, kappa]), accel=accel, alpha=sol.alpha,
        reference=ref, corridor=corridor, options=opts, length=ds * len(u), lap_time=lap_time,
        cost_centerline=corridor.base.curvature_cost(), cost_raceline=curve.curvature_cost(),
        max_abs_kappa=float(np.max(np.abs(kappa))), min_edge_distance=float(np.min(dist)),
        iterations=sol.iterations, runtime=time.perf_counter() - t0)


def write_raceline(path: str | Path, result: RacelineResult, source: str = "") -> None:
    """The standard raceline CSV (closed, psi from north) of `result`."""
    o = result.options
    comment = (f"minimum-curvature raceline (pwl.raceline {ALGORITHM_VERSION}) from "
               f"{source or 'a centerline'}; width_car={o.width_car} margin={o.margin} "
               f"v_max={o.v_max} a_lat_max={o.a_lat_max} a_long_max={o.a_long_max} "
               f"a_brake_max={o.a_brake_max}; lap time {result.lap_time:.3f} s")
    write_raceline_csv(path, result.waypoints, accel=result.accel, psi_convention="north",
                       comment=comment)


def load_or_optimize(centerline_path: str | Path | None, cache_dir: str | Path,
                     map_path: str | Path | None = None, **options) -> Path:
    """Path of the raceline CSV for a centerline file (or, without one, for a map), cached.

    Computed once: the cache key hashes the centerline file's bytes (and the map's occupancy
    grid when `map_path` is given), the options and the algorithm version, so a changed input or
    option gives a new file. With a map the line is also checked against its walls: a line that
    would put the car's side into a wall (widths wider than the map's free space) is a
    TrackError. Files are written under a temporary name and renamed, so concurrent runs never
    read a half-written raceline; a `.json` summary sits next to the CSV.
    """
    opts = RacelineOptions(**options)
    occ = load_map(map_path) if map_path is not None else None
    if centerline_path is None and occ is None:
        raise TrackError("an optimised raceline needs a centerline CSV or a map")
    key = hashlib.sha256()
    if centerline_path is not None:
        centerline_path = Path(centerline_path)
        if not centerline_path.is_file():
            raise TrackError(f"centerline file not found: {centerline_path}")
        key.update(centerline_path.read_bytes())
        stem, source = centerline_path.stem, centerline_path.name
    else:
        stem, source = Path(map_path).stem, Path(map_path).name
    if occ is not None:
        key.update(np.packbits(occ.occupied).tobytes())
        key.update(repr((occ.shape, occ.resolution, occ.origin)).encode())
    key.update(json.dumps(asdict(opts), sort_keys=True).encode() + ALGORITHM_VERSION.encode())
    out = Path(cache_dir) / f"{stem}_raceline_{key.hexdigest()[:16]}.csv"
    if out.is_file():
        return out
    centerline = (read_centerline_csv(centerline_path) if centerline_path is not None
                  else centerline_from_map(occ))
    result = optimize_raceline(centerline, **asdict(opts))
    summary = dict(result.summary(), source=source, options=asdict(opts))
    if occ is not None:
        summary["min_wall_distance_m"] = wall = min_wall_distance(occ, result.waypoints[:, :2])
        if wall < 0.5 * opts.width_car:
            raise TrackError(f"{source}: the raceline passes {wall:.3f} m from a wall of "
                             f"{Path(map_path).name}, less than half the car's width: the "
                             "centerline widths exceed the map's free space")
    out.parent.mkdir(parents=True, exist_ok=True)
    for target, write in ((out.with_suffix(".json"),
                           lambda p: p.write_text(json.dumps(summary, indent=2))),
                          (out, lambda p: write_raceline(p, result, source))):
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        write(tmp)
        os.replace(tmp, target)
    return out


# --------------------------------------------------------------------------- centerline from a map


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
    dist = lambda mask: cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2,  # noqa: E731
                                              cv2.DIST_MASK_PRECISE)
    d_in, d_out = dist(inner), dist(outer)
    near_inner = (inner | (region & (d_in < d_out))).astype(np.uint8)
    n_lab, labels = cv2.connectedComponents(near_inner, connectivity=8)
    seed = np.argwhere(inner)[0]
    contours, _ = cv2.findContours((labels == labels[seed[0], seed[1]]).astype(np.uint8),
                                   cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    px = max(contours, key=len)[:, 0, :].astype(float)  # (col, row) of the outline pixels
    xy = occ.pixel_to_world(px[:, 0] + 0.5, px[:, 1] + 0.5)
    area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
    if (area > 0) != (direction == "ccw"):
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


# --------------------------------------------------------------------------- benchmark


def synthetic_centerline(length: float = 300.0, width: float = 3.0, n: int = 3000) -> np.ndarray:
    """A smooth wavy closed track (polar curve with 3rd, 5th and 7th harmonics), constant width."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    r = 1.0 + 0.25 * np.cos(3 * t) + 0.1 * np.sin(5 * t + 0.5) + 0.05 * np.cos(7 * t)
    xy = np.column_stack([r * np.cos(t), r * np.sin(t)])
    xy *= length / np.sum(_chords(xy))
    return np.column_stack([xy, np.full(n, 0.5 * width), np.full(n, 0.5 * width)])


def bench_raceline(length: float = 300.0, **options) -> dict:
    """Runtime of `optimize_raceline` on a synthetic `length` m track (0.2 m nodes by default),
    as flat `raceline_*` entries for `python -m pwl.bench`."""
    result = optimize_raceline(synthetic_centerline(length), **options)
    tag = f"raceline_{length:.0f}m"
    return {f"{tag}_s": float(result.runtime), f"{tag}_nodes": len(result.alpha),
            f"{tag}_qps": int(result.iterations),
            f"{tag}_cost_ratio": float(result.cost_raceline / result.cost_centerline)}


# --------------------------------------------------------------------------- plot and CLI


def plot_raceline(result: RacelineResult, path: str | Path, occ: OccupancyMap | None = None) -> None:
    """Bounds, centerline and the raceline coloured by speed, to an image file (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(9, 9))
    if occ is not None:
        x0, y0, x1, y1 = occ.extent
        ax.imshow(occ.occupied, origin="lower", extent=(x0, x1, y0, y1), cmap="Greys", alpha=0.5)
    left, right = result.corridor.edges()
    for edge, label in ((left, "track edges"), (right, None)):
        ax.plot(*np.vstack([edge, edge[:1]]).T, color="k", lw=0.8, label=label)
    base = result.corridor.base.pts
    ax.plot(*np.vstack([base, base[:1]]).T, "--", color="0.5", lw=0.8, label="centerline")
    wp = np.vstack([result.waypoints, result.waypoints[:1]])
    segments = np.stack([wp[:-1, :2], wp[1:, :2]], axis=1)
    lines = LineCollection(segments, cmap="viridis", linewidths=2.0, label="raceline")
    lines.set_array(result.waypoints[:, 2])
    ax.add_collection(lines)
    fig.colorbar(lines, ax=ax, shrink=0.7, label="speed (m/s)")
    ax.plot(*wp[0, :2], "o", color="r", label="start")
    ax.set_aspect("equal")
    lo, hi = np.min(np.vstack([left, right]), axis=0), np.max(np.vstack([left, right]), axis=0)
    pad = 0.05 * np.max(hi - lo)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"lap {result.length:.1f} m, {result.lap_time:.2f} s; integral kappa^2 ds "
                 f"{result.cost_centerline:.2f} -> {result.cost_raceline:.2f} 1/m")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pwl.raceline",
        description="Minimum-curvature raceline with speed profile from a centerline CSV "
                    "(x_m, y_m, w_tr_right_m, w_tr_left_m) or from a ROS map.")
    parser.add_argument("centerline", nargs="?", help="centerline CSV (optional with --map)")
    parser.add_argument("-o", "--output", required=True, help="raceline CSV to write")
    parser.add_argument("--map", help="ROS map yaml: the centerline source if none is given, "
                                      "and the plot background")
    for flag, name, text in (("--width-car", "width_car", "car width (m)"),
                             ("--margin", "margin", "clearance between the car and the edge (m)"),
                             ("--spacing", "spacing", "waypoint spacing (m)"),
                             ("--v-max", "v_max", "top speed (m/s)"),
                             ("--a-lat-max", "a_lat_max", "lateral acceleration limit (m/s^2)"),
                             ("--a-long-max", "a_long_max", "acceleration limit (m/s^2)"),
                             ("--a-brake-max", "a_brake_max", "braking limit (m/s^2)")):
        default = getattr(RacelineOptions, name)
        parser.add_argument(flag, type=float, default=default, help=f"{text}, default {default}")
    parser.add_argument("--direction", choices=("ccw", "cw"), default="ccw",
                        help="driving direction for a centerline traced from --map")
    parser.add_argument("--plot", help="image file with bounds, centerline and speed-coloured raceline")
    args = parser.parse_args(argv)
    if args.centerline is None and args.map is None:
        parser.error("give a CENTERLINE csv, or --map to extract one")
    try:
        occ = load_map(args.map) if args.map else None
        if args.centerline is not None:
            centerline, source = read_centerline_csv(args.centerline), Path(args.centerline).name
        else:
            centerline, source = centerline_from_map(occ, direction=args.direction), Path(args.map).name
        result = optimize_raceline(centerline, width_car=args.width_car, margin=args.margin,
                                   spacing=args.spacing, v_max=args.v_max, a_lat_max=args.a_lat_max,
                                   a_long_max=args.a_long_max, a_brake_max=args.a_brake_max)
        write_raceline(args.output, result, source)
        if args.plot:
            plot_raceline(result, args.plot, occ)
    except (TrackError, ValueError, OSError) as e:
        print(f"pwl.raceline: error: {e}", file=sys.stderr)
        return 2
    r = result
    print(f"length            {r.length:.2f} m ({len(r.waypoints)} points, {r.options.spacing} m)")
    print(f"int kappa^2 ds    {r.cost_centerline:.3f} -> {r.cost_raceline:.3f} 1/m "
          "(centerline -> raceline)")
    print(f"max |kappa|       {r.max_abs_kappa:.3f} 1/m")
    print(f"min dist to edge  {r.min_edge_distance:.3f} m (clearance {r.options.clearance:.3f} m)")
    if occ is not None:
        print(f"min dist to walls {min_wall_distance(occ, r.waypoints[:, :2]):.3f} m (map)")
    print(f"lap time          {r.lap_time:.2f} s (v_max {r.options.v_max} m/s)")
    print(f"runtime           {r.runtime:.2f} s ({r.iterations} QPs)")
    print(f"wrote {args.output}")
    return 0


def min_wall_distance(occ: OccupancyMap, xy: np.ndarray) -> float:
    """Smallest distance (m) from points to an occupied cell's edge, from the distance transform."""
    import cv2
    from scipy.ndimage import map_coordinates

    dt = cv2.distanceTransform((~occ.occupied).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    cr = occ.world_to_pixel(xy) - 0.5
    return float(np.min(map_coordinates(dt, [cr[:, 1], cr[:, 0]], order=1)) * occ.resolution
                 - 0.5 * occ.resolution)


if __name__ == "__main__":
    sys.exit(main())
