r"""Closed C2 cubic spline through the raceline nodes, and its linearisation.

Through the r_i runs the closed C2 cubic spline with chord-length knot spacing
h_i = |r_{i+1} - r_i|. Its node second derivatives M_i solve the cyclic tridiagonal system
(x and y separately)

    h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1}
        = 6 (r_{i+1} - r_i) / h_i - 6 (r_i - r_{i-1}) / h_{i-1},        i.e.   A(h) M = B(h) r,

its first derivatives are D_i = (r_{i+1} - r_i)/h_i - h_i (2 M_i + M_{i+1})/6 and its node
curvature is kappa_i = (D_i x M_i) / |D_i|^3 (2-D cross product).

The linearisation (`residual_jacobians`) is described in `pwl.raceline.qp`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from pwl.raceline.geometry import chords, cross, cyclic


def spline_system(h: np.ndarray) -> tuple[sp.csc_matrix, sp.csc_matrix]:
    """(A, B) with A M = B r for the node second derivatives of the closed spline (knots h)."""
    hp = np.roll(h, 1)  # h_{i-1}
    return cyclic(hp, 2.0 * (hp + h), h), cyclic(6.0 / hp, -6.0 / hp - 6.0 / h, 6.0 / h)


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
    h = chords(pts)
    A, B = spline_system(h)
    M = splu(A).solve(B @ pts)
    M_next = np.roll(M, -1, axis=0)
    D = (np.roll(pts, -1, axis=0) - pts) / h[:, None] - h[:, None] * (2.0 * M + M_next) / 6.0
    kappa = cross(D, M) / np.linalg.norm(D, axis=1) ** 3
    return NodeGeometry(pts, h, M, D, kappa, 0.5 * (h + np.roll(h, 1)))


def _shift_prev(n: int) -> sp.csc_matrix:
    """(S v)_i = v_{i-1} (cyclic)."""
    return cyclic(np.ones(n), np.zeros(n), np.zeros(n))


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
    H = cyclic(np.zeros(n), -np.einsum("ij,ij->i", chord, normals),
                np.einsum("ij,ij->i", chord, np.roll(normals, -1, axis=0)))
    M_prev, M_next = np.roll(M, 1, axis=0), np.roll(M, -1, axis=0)
    dr_prev = r - np.roll(r, 1, axis=0)
    F_hprev = M_prev + 2.0 * M - 6.0 * dr_prev / np.roll(h, 1)[:, None] ** 2   # d row_i / d h_{i-1}
    F_h = 2.0 * M + M_next + 6.0 * (np.roll(r, -1, axis=0) - r) / h[:, None] ** 2  # d row_i / d h_i
    E_r = cyclic(np.zeros(n), -1.0 / h, 1.0 / h)                               # d D_i / d r
    E_M = cyclic(np.zeros(n), -h / 3.0, -h / 6.0)                              # d D_i / d M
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
