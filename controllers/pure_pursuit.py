"""Pure Pursuit (paper eq. 7): steer along the arc through the path point one lookahead away."""
from __future__ import annotations

import math

from pydantic import Field

from controllers.base import PolylineController, TrackingParams
from pwl.core.registry import register


class PurePursuitParams(TrackingParams):
    lookahead: float = Field(0.8, gt=0, le=100, description="lookahead distance L [m]")


@register("controller", "pure_pursuit")
class PurePursuit(PolylineController):
    """Steering delta = atan(2 L_wb y_c / d^2) towards the lookahead point (car frame y_c)."""

    Params = PurePursuitParams

    def steer(self, line, x, y, v, th):
        i, t, d2 = line.project(x, y)
        lookahead = self.params.lookahead
        if d2 >= lookahead * lookahead:
            # Farther from the path than the lookahead: no intersection exists, head for the path.
            lx, ly = line.x[i] + t * line.dx[i], line.y[i] + t * line.dy[i]
        else:
            lx, ly = line.circle_exit(i, t, x, y, lookahead)
        self.debug["lookahead_point"] = (lx, ly)  # what the renderer draws (an array in frame data)
        return self.steering_to(x, y, th, lx, ly), i, t

    def steering_to(self, x: float, y: float, th: float, lx: float, ly: float) -> float:
        """Eq. 7: curvature 2 y_c / d^2 of the arc from the rear axle through (lx, ly)."""
        dx, dy = lx - x, ly - y
        d2 = dx * dx + dy * dy
        if d2 < 1e-12:  # the target is the car itself (path ends at the car)
            return 0.0
        y_c = -math.sin(th) * dx + math.cos(th) * dy
        steer = math.atan(2.0 * self.vehicle.wheelbase * y_c / d2)
        limit = self.vehicle.max_steer
        return min(max(steer, -limit), limit)
