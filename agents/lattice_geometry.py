"""The lattice planner's small geometry helpers (agents/lattice.py): the quintic transition basis, sliding-window minima / maxima over grid columns, and the speed of a swerve."""
from __future__ import annotations

import numpy as np


def quintic_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hermite quintic h0 (value 1 -> 0) and h1 (slope 1 -> 0), zero curvature at both ends, u in [0, 1]."""
    u2, u3 = u * u, u * u * u
    h0 = 1.0 - u3 * (10.0 - 15.0 * u + 6.0 * u2)
    h1 = u - u3 * (6.0 - 8.0 * u + 3.0 * u2)
    return h0, h1


def _sliding(x: np.ndarray, n: int, op) -> np.ndarray:
    """op (np.minimum / np.maximum) over windows of n consecutive columns (out[:, j] covers j .. j+n-1)."""
    out, width = x, 1
    while width < n:
        step = min(width, n - width)
        out = op(out[:, :-step], out[:, step:])
        width += step
    return out


def swerve_ratios(offsets: np.ndarray, stations: np.ndarray, path: np.ndarray, S: np.ndarray, predict_time: float,
                  lat_accel: float) -> np.ndarray:
    """Per plan (rows of `offsets` (C, n) at the even `stations` (n,)), the fraction of the reference's speed at
    which a car on it needs no more lateral acceleration than `lat_accel` (or than the reference itself needs
    there, if more), at most 1. The plan's curvature at each inner station is kappa_ref / (1 - kappa_ref l) + l''
    (small heading error); kappa_ref and the reference's speed come from the car-frame horizon path (H, 2) with
    its points' stations S, which are predict_time / (H - 1) apart in time."""
    h = stations[1] - stations[0]
    l = offsets[:, 1:-1]
    l2 = (offsets[:, 2:] - 2.0 * l + offsets[:, :-2]) / (h * h)
    seg = np.diff(path, axis=0)
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    mid = 0.5 * (S[1:] + S[:-1])
    inner = stations[1:-1]
    k_ref = np.interp(inner, S[1:-1], np.diff(heading) / np.maximum(np.diff(mid), 1e-6))
    v = np.interp(inner, mid, np.diff(S) * (len(S) - 1) / predict_time)
    kappa = k_ref / np.maximum(1.0 - k_ref * l, 0.2) + l2
    allowed = np.maximum(lat_accel, v * v * np.abs(k_ref))
    return np.minimum(np.sqrt(allowed / np.maximum(v * v * np.abs(kappa), 1e-9)).min(axis=1), 1.0)
