"""The base of the geometric controllers (Pure Pursuit, Stanley, LQR): the path as a `Polyline`."""
from __future__ import annotations

import abc

import numpy as np
from pydantic import Field

from pwl.core.geometry import Polyline
from pwl.core.interfaces import Controller, StrictModel


class TrackingParams(StrictModel):
    """What every geometric controller's parameters share."""

    speed: float | None = Field(None, gt=0, le=100, description="speed command [m/s]; None = the env's speed (env.speed; the path's v outside an env)")


class PolylineController(Controller):
    """The path as a plain-float `Polyline` (pwl/core/geometry.py), rebuilt once per planning step.

    `control` unpacks the state, asks the subclass's `steer` for a steering angle and the path
    point it aimed from, clips the steering to the vehicle's limit and commands `params.speed`
    (the path's speed at that point when it is None).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._line: Polyline | None = None
        self._stale = False  # a path is set whose Polyline is not built yet

    def reset(self) -> None:
        super().reset()
        self._line, self._stale = None, False

    def set_path(self, path: np.ndarray) -> None:
        super().set_path(path)
        self._line, self._stale = None, len(self.path) > 0  # built at the first control (the env's compiled
        # substeps, envs/fast_substeps.py, read the path itself and never need it)

    def control(self, state) -> tuple[float, float]:
        x, y, v, th = float(state[0]), float(state[1]), float(state[2]), float(state[3])
        if self._stale:
            self._line, self._stale = Polyline(self.path), False
        line = self._line
        if line is None:
            return 0.0, 0.0
        steer, i, t = self.steer(line, x, y, v, th)
        speed = self.params.speed if self.params.speed is not None else line.interp(line.v, i, t)
        limit = self.vehicle.max_steer
        return min(max(steer, -limit), limit), float(speed)

    @abc.abstractmethod
    def steer(self, line: Polyline, x: float, y: float, v: float, th: float) -> tuple[float, int, float]:
        """(steering angle before clipping, segment i, parameter t of the path point whose speed is commanded)."""
