r"""Minimum-curvature raceline (Heilmeier et al. 2019; paper eq. 2-3) with a speed profile.

Given a closed centerline with track widths, find the lateral shifts alpha_i of its points that
minimise the curvature of the line through the shifted points, then give that line a speed
profile. Output: reference waypoints `[x, y, v, theta, kappa]` at even arc-length spacing.

Geometry
--------
The centerline is smoothed and resampled to reference points p_i (i = 0..N-1, closed) with unit
LEFT normals n_i (positive alpha = left, the offset convention of DESIGN.md §4). The raceline
goes through

    r_i = p_i + alpha_i n_i,       -(w_right_i - c) <= alpha_i <= w_left_i - c,    (eq. 3)

where c = w_car/2 + margin, and w_right / w_left are the distances to the right / left track
edge when driving in row order. Through the r_i runs the closed C2 cubic spline with chord-length
knot spacing h_i = |r_{i+1} - r_i|; its second derivatives M_i at the nodes solve the cyclic
tridiagonal system (one row per node, x and y separately)

    h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1}
        = 6 (r_{i+1} - r_i) / h_i - 6 (r_i - r_{i-1}) / h_{i-1},     i.e.  A M = B r,

its first derivatives are D_i = (r_{i+1} - r_i) / h_i - h_i (2 M_i + M_{i+1}) / 6, and the
curvature at node i is kappa_i = (D_i x M_i) / |D_i|^3 (2-D cross product).

Objective and QP
----------------
Eq. 2 asks for min sum kappa_i^2. Weighting each node by the arc length it stands for,
ds_i = (h_{i-1} + h_i) / 2, makes the sum the integral of kappa^2 over the lap, independent of
the spacing. kappa is nonlinear in alpha, so it is linearised around the current iterate
(alpha^k, M^k) (Gauss-Newton):

    kappa ~= kappa^k + G_a (alpha - alpha^k) + G_x (M_x - M_x^k) + G_y (M_y - M_y^k),

where G_a, G_x, G_y are the (sparse, bidiagonal) derivatives of kappa_i through D_i and M_i.
Heilmeier et al. freeze D_i at the reference line and eliminate M with a dense inverse of A; here
M and kappa stay QP variables tied by sparse equality constraints, so every matrix is banded and
a 300 m track at 0.2 m (1500 nodes) solves in a fraction of a second with OSQP:

    minimise    sum_i ds_i kappa_i^2  +  lam * sum_i ds_i (alpha_i - alpha_i^k)^2
    over        z = [alpha, M_x, M_y, kappa]
    subject to  A M_x - B diag(n_x) alpha = B p_x,     A M_y - B diag(n_y) alpha = B p_y,
                kappa - G_a alpha - G_x M_x - G_y M_y = kappa^k - G_a alpha^k - ...,
                max(lo, alpha^k - Delta) <= alpha <= min(hi, alpha^k + Delta).

The cost is the TRUE linearised sum kappa_i^2 ds_i: OSQP minimises 1/2 z'Pz + q'z and we pass
P = 2 diag(ds) on the kappa block. (The TUM reference implementation, `opt_min_curv`, builds its
linear term for alpha'H alpha but hands H to a 1/2 alpha'H alpha solver, which doubles the linear
term relative to the quadratic one; we do not copy that.) The small proximal term `lam` keeps the
step unique where curvature does not depend on alpha (a line shifted rigidly along a straight),
and Delta is a trust region that halves when a step does not lower the true (re-splined) cost.
Each iteration re-splines through the new points (new h, D, M), re-linearises and solves again
until the node curvature changes by less than `tol`.

Speed profile
-------------
v_i <= min(v_max, sqrt(a_lat_max / |kappa_i|)); a forward pass accelerates with what the friction
ellipse leaves, a_long_max sqrt(1 - (v^2 kappa / a_lat_max)^2), and a backward pass brakes the
same way with a_brake_max. Both passes start at the slowest point of the lap, where the speed is
known to sit on its limit, and run once around the loop, so the profile closes over the seam.

Also here: `centerline_from_map` (centerline + widths from the free space of a ROS map),
`load_or_optimize` (cached raceline file for experiments), `bench_raceline`, and the CLI
`python -m pwl.raceline CENTERLINE.csv -o RACELINE.csv [--map MAP.yaml] [--plot out.png]`.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import CubicSpline, splev, splprep
from scipy.sparse.linalg import splu

from envs.track import OccupancyMap, TrackError, load_map, read_centerline_csv, write_raceline_csv

# Bump when the algorithm changes so cached racelines are recomputed.
ALGORITHM_VERSION = "mincurv-1"

DEFAULTS = dict(width_car=0.31, margin=0.05, spacing=0.2, step=0.2, smoothing=0.02,
                max_iter=30, tol=1e-3, v_max=8.0, a_lat_max=6.0, a_long_max=4.0,
                a_brake_max=6.0)


# --------------------------------------------------------------------------- closed curves


def _chords(pts: np.ndarray) -> np.ndarray:
    """Lengths |p_{i+1} - p_i| of the closed polygon through `pts` (the closing chord last)."""
    return np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)


def _left_normals(tangents: np.ndarray) -> np.ndarray:
    t = tangents / np.linalg.norm(tangents, axis=-1, keepdims=True)
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


class ClosedCurve:
    """The C2 periodic cubic spline through closed `pts` (n, 2), chord-length parameter u.

    Node i sits at u = knots[i]; u is close to (but not exactly) arc length. This is the same
    spline the QP models, evaluated between the nodes by scipy.
    """

    def __init__(self, pts: np.ndarray):
        self.pts = np.asarray(pts, dtype=float)
        self.h = _chords(self.pts)
        if np.min(self.h) <= 1e-9:
            raise ValueError("closed curve has repeated consecutive points")
        self.knots = np.concatenate([[0.0], np.cumsum(self.h)])
        self.period = float(self.knots[-1])
        self._spline = CubicSpline(self.knots, np.vstack([self.pts, self.pts[:1]]),
                                   bc_type="periodic")

    def __call__(self, u, nu: int = 0) -> np.ndarray:
        return self._spline(np.mod(u, self.period), nu)

    def heading_curvature(self, u) -> tuple[np.ndarray, np.ndarray]:
        d1, d2 = self(u, 1), self(u, 2)
        kappa = (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]) / np.linalg.norm(d1, axis=-1) ** 3
        return np.arctan2(d1[..., 1], d1[..., 0]), kappa

    def normals(self, u) -> np.ndarray:
        return _left_normals(self(u, 1))

    def arc_length_table(self, per_segment: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """Dense (u, s) samples over one lap, s by Simpson's rule on |r'(u)| per sub-interval."""
        frac = np.linspace(0.0, 1.0, per_segment + 1)[:-1]
        u = (self.knots[:-1, None] + frac[None, :] * self.h[:, None]).ravel()
        u = np.append(u, self.period)
        mid = 0.5 * (u[1:] + u[:-1])
        speed = lambda x: np.linalg.norm(self(x, 1), axis=-1)  # noqa: E731
        ds = np.diff(u) / 6.0 * (speed(u[:-1]) + 4.0 * speed(mid) + speed(u[1:]))
        return u, np.concatenate([[0.0], np.cumsum(ds)])

    @property
    def length(self) -> float:
        return float(self.arc_length_table()[1][-1])

    def resample(self, spacing: float) -> tuple[np.ndarray, float]:
        """Parameters of m points evenly spaced in arc length (u[0] = 0) and the true spacing."""
        u_tab, s_tab = self.arc_length_table()
        m = max(4, int(round(s_tab[-1] / spacing)))
        s = np.arange(m) * (s_tab[-1] / m)
        return np.interp(s, s_tab, u_tab), s_tab[-1] / m

    def curvature_cost(self) -> float:
        """Integral of kappa^2 ds over one lap (dense Simpson sampling of the spline)."""
        u, s = self.arc_length_table()
        k2 = self.heading_curvature(u)[1] ** 2
        return float(np.sum(0.5 * (k2[1:] + k2[:-1]) * np.diff(s)))

    def project(self, q: np.ndarray, u0: np.ndarray, iters: int = 5) -> np.ndarray:
        """Parameters of the foot points of `q` (m, 2) on the curve, Gauss-Newton from `u0`."""
        u = np.asarray(u0, dtype=float).copy()
        for _ in range(iters):
            d1 = self(u, 1)
            u += np.einsum("ij,ij->i", q - self(u), d1) / np.einsum("ij,ij->i", d1, d1)
        return np.mod(u, self.period)


# --------------------------------------------------------------------------- reference line


@dataclass(frozen=True)
class Reference:
    """Smoothed, resampled centerline: points, left normals, widths and alpha bounds at the nodes."""

    curve: ClosedCurve
    normals: np.ndarray
    w_right: np.ndarray
    w_left: np.ndarray

    @property
    def xy(self) -> np.ndarray:
        return self.curve.pts

    def bounds(self, clearance: float) -> tuple[np.ndarray, np.ndarray]:
        """alpha bounds (lo, hi) keeping `clearance` to both edges (eq. 3)."""
        lo, hi = -(self.w_right - clearance), self.w_left - clearance
        # A shift towards the centre of curvature beyond the local radius folds the line over
        # itself (neighbouring normals cross); keep it below 90 % of the radius.
        kappa = self.curve.heading_curvature(self.curve.knots[:-1])[1]
        with np.errstate(divide="ignore"):
            radius = np.where(np.abs(kappa) > 1e-9, 0.9 / np.abs(kappa), np.inf)
        hi = np.where(kappa > 0, np.minimum(hi, radius), hi)
        lo = np.where(kappa < 0, np.maximum(lo, -radius), lo)
        return lo, hi

    def lateral_offsets(self, q: np.ndarray, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                          np.ndarray]:
        """Signed left offsets of points `q` from the reference and the widths at their feet."""
        u = self.curve.project(q, u0)
        d = np.einsum("ij,ij->i", q - self.curve(u), self.curve.normals(u))
        w_r = np.interp(u, self.curve.knots, np.append(self.w_right, self.w_right[0]))
        w_l = np.interp(u, self.curve.knots, np.append(self.w_left, self.w_left[0]))
        return d, w_r, w_l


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
    keep = _chords(c[:, :2]) > 1e-9 * max(step, 1e-9)
    c = c[keep]
    if len(c) < 4:
        raise TrackError(f"centerline needs at least 4 distinct points, got {len(c)}")
    return c


def prepare_reference(centerline: np.ndarray, step: float = 0.2,
                      smoothing: float = 0.02) -> Reference:
    """Smooth the centerline with a periodic spline and resample it every ~`step` metres.

    `smoothing` is the RMS distance (m) the smoothed line may keep from the input points (pixel
    centerlines zig-zag by ~1/2 px). Smoothing moves the line sideways by a few cm, so the widths
    are corrected by that move: a point that ends up d to the left of its input point has its
    left edge d closer and its right edge d further away. The bounds stay where the data put them.
    """
    c = validate_centerline(centerline)
    closed = np.vstack([c[:, :2], c[:1, :2]])
    tck, u_in = splprep(closed.T, s=len(closed) * smoothing ** 2, per=True, quiet=2)
    u_in = u_in[:-1]
    # Width correction at the input points (see docstring).
    foot = np.column_stack(splev(u_in, tck))
    n_in = _left_normals(np.column_stack(splev(u_in, tck, der=1)))
    d = np.einsum("ij,ij->i", c[:, :2] - foot, n_in)
    w_right, w_left = c[:, 2] - d, c[:, 3] + d
    # Even arc-length resampling of the smoothed line.
    u_dense = np.linspace(0.0, 1.0, 20 * len(closed) + 1)
    s_dense = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(
        np.column_stack(splev(u_dense, tck)), axis=0).T))])
    n = max(8, int(round(s_dense[-1] / step)))
    u = np.interp(np.arange(n) * s_dense[-1] / n, s_dense, u_dense)
    curve = ClosedCurve(np.column_stack(splev(u, tck)))
    return Reference(curve=curve, normals=curve.normals(curve.knots[:-1]),
                     w_right=np.interp(u, u_in, w_right, period=1.0),
                     w_left=np.interp(u, u_in, w_left, period=1.0))


def check_width(ref: Reference, clearance: float, width_car: float, margin: float) -> None:
    """A track narrower than the car plus margins is an error, not a line through the wall."""
    width = ref.w_right + ref.w_left
    bad = np.flatnonzero(width < 2.0 * clearance)
    if len(bad):
        i = bad[np.argmin(width[bad])]
        x, y = ref.xy[i]
        raise TrackError(
            f"track too narrow for the car at ({x:.2f}, {y:.2f}) m ({len(bad)} of {len(width)} "
            f"points): width {width[i]:.3f} m < car width {width_car:.3f} m + 2 x margin "
            f"{margin:.3f} m")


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
    A = _cyclic(hp, 2.0 * (hp + h), h)
    B = _cyclic(6.0 / hp, -6.0 / hp - 6.0 / h, 6.0 / h)
    return A, B


@dataclass
class NodeGeometry:
    """Spline quantities at the nodes of the closed spline through `pts` (chord knots)."""

    pts: np.ndarray
    h: np.ndarray
    M: np.ndarray       # second derivatives (n, 2)
    D: np.ndarray       # first derivatives (n, 2)
    kappa: np.ndarray
    ds: np.ndarray      # arc length per node, (h_{i-1} + h_i) / 2

    @property
    def cost(self) -> float:
        """sum kappa_i^2 ds_i: the node quadrature of the integral of kappa^2."""
        return float(np.sum(self.ds * self.kappa ** 2))


def node_geometry(pts: np.ndarray) -> NodeGeometry:
    h = _chords(pts)
    A, B = spline_system(h)
    M = splu(A).solve(B @ pts)
    D = (np.roll(pts, -1, axis=0) - pts) / h[:, None] - h[:, None] * (2.0 * M + np.roll(M, -1, axis=0)) / 6.0
    kappa = (D[:, 0] * M[:, 1] - D[:, 1] * M[:, 0]) / np.linalg.norm(D, axis=1) ** 3
    return NodeGeometry(pts, h, M, D, kappa, 0.5 * (h + np.roll(h, 1)))


def curvature_jacobians(g: NodeGeometry, normals: np.ndarray):
    """Sparse d kappa / d alpha (through D), d kappa / d M_x and d kappa / d M_y at `g`.

    kappa = (D_x M_y - D_y M_x) / |D|^3 with D_i = (r_{i+1} - r_i)/h_i - h_i (2 M_i + M_{i+1})/6
    and r = p + diag(n) alpha; h is held fixed (it is refreshed each iteration).
    """
    (Dx, Dy), (Mx, My), h = g.D.T, g.M.T, g.h
    nd = np.hypot(Dx, Dy)
    k_Dx = My / nd ** 3 - 3.0 * g.kappa * Dx / nd ** 2
    k_Dy = -Mx / nd ** 3 - 3.0 * g.kappa * Dy / nd ** 2
    k_Mx, k_My = -Dy / nd ** 3, Dx / nd ** 3
    nx, ny = normals.T
    zero = np.zeros_like(h)
    # dD_i/dr_i = -1/h_i, dD_i/dr_{i+1} = 1/h_i;  dD_i/dM_i = -h_i/3, dD_i/dM_{i+1} = -h_i/6.
    G_a = _cyclic(zero, -(k_Dx * nx + k_Dy * ny) / h, (k_Dx * np.roll(nx, -1) + k_Dy * np.roll(ny, -1)) / h)
    G_x = _cyclic(zero, k_Mx - k_Dx * h / 3.0, -k_Dx * h / 6.0)
    G_y = _cyclic(zero, k_My - k_Dy * h / 3.0, -k_Dy * h / 6.0)
    return G_a, G_x, G_y


# --------------------------------------------------------------------------- the QP


_OSQP_SETTINGS = dict(verbose=False, eps_abs=1e-7, eps_rel=1e-7, polishing=True, max_iter=20000,
                      scaled_termination=False)


def _solve_step(ref: Reference, alpha_k: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                damping: float) -> np.ndarray:
    """One Gauss-Newton step: minimise the linearised sum kappa^2 ds within [lo, hi]."""
    import osqp

    n = len(alpha_k)
    g = node_geometry(ref.xy + alpha_k[:, None] * ref.normals)
    A, B = spline_system(g.h)
    G_a, G_x, G_y = curvature_jacobians(g, ref.normals)
    I, Z = sp.identity(n, format="csc"), sp.csc_matrix((n, n))
    nx, ny = sp.diags(ref.normals[:, 0]), sp.diags(ref.normals[:, 1])
    # Rows: spline x, spline y, linearised curvature, alpha bounds (see module docstring).
    Aqp = sp.bmat([[-B @ nx, A, Z, Z],
                   [-B @ ny, Z, A, Z],
                   [-G_a, -G_x, -G_y, I],
                   [I, Z, Z, Z]], format="csc")
    kappa0 = g.kappa - G_a @ alpha_k - G_x @ g.M[:, 0] - G_y @ g.M[:, 1]
    eq = np.concatenate([B @ ref.xy[:, 0], B @ ref.xy[:, 1], kappa0])
    l = np.concatenate([eq, lo])
    u = np.concatenate([eq, hi])
    lam = damping * g.ds
    P = sp.diags(np.concatenate([2.0 * lam, np.zeros(2 * n), 2.0 * g.ds]), format="csc")
    q = np.concatenate([-2.0 * lam * alpha_k, np.zeros(3 * n)])
    solver = osqp.OSQP()
    solver.setup(P, q, Aqp, l, u, **_OSQP_SETTINGS)
    solver.warm_start(x=np.concatenate([alpha_k, g.M[:, 0], g.M[:, 1], g.kappa]))
    res = solver.solve()
    if res.info.status_val not in (1, 2):  # solved, solved inaccurate
        raise TrackError(f"minimum-curvature QP failed: {res.info.status}")
    return np.clip(res.x[:n], lo, hi)


@dataclass
class _Solution:
    alpha: np.ndarray
    geometry: NodeGeometry
    iterations: int


def solve_min_curvature(ref: Reference, lo: np.ndarray, hi: np.ndarray, alpha0=None,
                        max_iter: int = 30, tol: float = 1e-3, damping: float = 1e-4) -> _Solution:
    """Iterate linearised QPs with a trust region until the node curvature settles (< `tol`)."""
    alpha = np.clip(np.zeros(len(lo)) if alpha0 is None else alpha0, lo, hi)
    g = node_geometry(ref.xy + alpha[:, None] * ref.normals)
    radius = float(np.max(hi - lo))  # trust region: initially the whole track
    it = 0
    for it in range(1, max_iter + 1):
        new = _solve_step(ref, alpha, np.maximum(lo, alpha - radius), np.minimum(hi, alpha + radius),
                          damping)
        g_new = node_geometry(ref.xy + new[:, None] * ref.normals)
        step = float(np.max(np.abs(new - alpha)))
        if g_new.cost > g.cost * (1.0 + 1e-9) and step > 1e-6:
            radius = 0.5 * step  # the linearisation was too optimistic: shorter step
            continue
        change = float(np.max(np.abs(g_new.kappa - g.kappa)))
        alpha, g = new, g_new
        radius = max(radius, 2.0 * step)
        if change < tol:
            break
    return _Solution(alpha, g, it)


# --------------------------------------------------------------------------- speed profile


def speed_profile(kappa: np.ndarray, ds: float, v_max: float = 8.0, a_lat_max: float = 6.0,
                  a_long_max: float = 4.0, a_brake_max: float = 6.0) -> tuple[np.ndarray, np.ndarray, float]:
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
