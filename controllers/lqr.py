"""LQR lateral controller: curvature feedforward plus state feedback on [lateral, heading] error.

The error model is the kinematic bicycle around the path at speed v: e' = v theta_e,
theta_e' = (v / L) (delta - delta_ff). Gains come from python-control's `dlqr` on its ZOH
discretisation at the substep dt and are cached per speed bucket.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import Field, field_validator

from controllers.base import PolylineController, TrackingParams
from pwl.core.geometry import wrap
from pwl.core.registry import register


class LQRParams(TrackingParams):
    Q: list[float] = Field([1.0, 0.5], description="diagonal weights on [e, theta_e]")
    R: list[float] = Field([1.0], description="weight on the steering feedback")
    speed_bucket: float = Field(0.1, gt=0, le=10, description="gains are cached per bucket of speed [m/s]")
    min_gain_speed: float = Field(0.5, gt=0, le=100, description="gains below this speed use it [m/s]")

    @field_validator("Q")
    @classmethod
    def _q_psd(cls, v):
        if len(v) != 2 or any(not math.isfinite(w) or w < 0 for w in v):
            raise ValueError(f"Q needs 2 entries >= 0 (positive semidefinite), got {v}")
        return v

    @field_validator("R")
    @classmethod
    def _r_pd(cls, v):
        if len(v) != 1 or not (math.isfinite(v[0]) and v[0] > 0):
            raise ValueError(f"R needs 1 entry > 0 (positive definite), got {v}")
        return v


@register("controller", "lqr")
class LQR(PolylineController):
    """delta = atan(L kappa) - K(v) [e, theta_e] at the rear axle (e > 0 left of the path)."""

    Params = LQRParams

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # speed bucket -> (k_e, k_theta); not episode state (it depends only on the params),
        # so reset() keeps it
        self._gains: dict[int, tuple[float, float]] = {}

    def gains(self, speed: float) -> tuple[float, float]:
        """LQR gains for |speed| (rounded to its bucket, floored at min_gain_speed)."""
        p = self.params
        bucket = round(max(abs(speed), p.min_gain_speed) / p.speed_bucket)
        if bucket not in self._gains:
            self._gains[bucket] = self._solve_gains(max(bucket * p.speed_bucket, p.min_gain_speed))
        return self._gains[bucket]

    def _solve_gains(self, v: float) -> tuple[float, float]:
        import control  # ~1 s import: only when a gain is first needed

        L = self.vehicle.wheelbase
        A = np.array([[0.0, v], [0.0, 0.0]])
        B = np.array([[0.0], [v / L]])
        plant = control.c2d(control.ss(A, B, np.eye(2), np.zeros((2, 1))), self.dt, method="zoh")
        K, _, _ = control.dlqr(plant.A, plant.B, np.diag(self.params.Q), np.diag(self.params.R))
        return float(K[0, 0]), float(K[0, 1])

    def steer(self, line, x, y, v, th):
        i, t, _ = line.project(x, y)
        e = line.lateral_error(i, x, y)
        theta_e = wrap(th - line.interp(line.heading, i, t))
        k_e, k_th = self.gains(v)
        feedforward = math.atan(self.vehicle.wheelbase * line.interp(line.kappa, i, t))
        return feedforward - k_e * e - k_th * theta_e, i, t
