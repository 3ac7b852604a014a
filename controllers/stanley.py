"""Stanley controller: steer out the heading error plus atan of the front-axle cross-track error.

delta = (theta_path - theta) - atan(gain * e_front / (softening + |v|)), e_front > 0 left of path.
"""
from __future__ import annotations

import math

from pydantic import Field

from controllers.base import PolylineController, TrackingParams
from pwl.core.geometry import wrap
from pwl.core.registry import register


class StanleyParams(TrackingParams):
    gain: float = Field(2.0, gt=0, le=1000, description="cross-track gain k [1/s]")
    softening: float = Field(1.0, gt=0, le=1000, description="speed softening k_s [m/s]; keeps v=0 finite")


@register("controller", "stanley")
class Stanley(PolylineController):
    """Front-axle Stanley law (Hoffmann et al. 2007) on the kinematic bicycle."""

    Params = StanleyParams

    def steer(self, line, x, y, v, th):
        # The law is stated at the front axle: there the heading term alone already turns the
        # car onto a curved path, without the rear-axle corner cutting.
        fx = x + self.vehicle.wheelbase * math.cos(th)
        fy = y + self.vehicle.wheelbase * math.sin(th)
        i, t, _ = line.project(fx, fy)
        e = line.lateral_error(i, fx, fy)
        heading_error = wrap(line.interp(line.heading, i, t) - th)
        p = self.params
        steer = heading_error - math.atan(p.gain * e / (p.softening + abs(v)))
        nx, ny = -line.dy[i] / line.seg_len[i], line.dx[i] / line.seg_len[i]  # left normal
        self.debug["front_axle_target"] = (fx - e * nx, fy - e * ny)
        return steer, i, t
