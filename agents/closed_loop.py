"""Where a Pure Pursuit car on a plan actually drives: the lattice's closed-loop check (`closed_loop_checks`).

The lattice (agents/lattice.py) costs each candidate with a linear, small-angle model of how Pure Pursuit
tracks it. In a hairpin, or on a plan that bends hard round a box's corner, the car cuts inside that model's
line and clips the box the plan cleared (docs/nudging.md, "The lattice's own collisions"). This check
simulates the car instead: the env's own closed-loop kernel (controllers/pursuit_kernel.py, Pure Pursuit on the
kinematic bicycle with its steering-rate and acceleration limits) on the candidate's modified path in the car
frame, from the car's estimated speed and steering angle, for `time_s`; the clearance is the smallest gap
between the car's rectangle at those poses and the obstacle points of the scan (negative inside).

The car's speed and steering angle are not in the observation (the speed is with `ego_speed`): the check
carries them over from its own rollout of the plan the lattice chose one planning step earlier (exact when
the car drove that plan on the kinematic model), from standstill after a reset.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from controllers.pursuit_kernel import pure_pursuit_substeps
from pwl.core.geometry import path_heading
from pwl.core.interfaces import VehicleParams
from pwl.core.planning import modified_path


@numba.njit(cache=True, nogil=True)
def _rectangle_clearance(poses, points, rear, front, half_width):
    best = math.inf
    for i in range(poses.shape[0]):
        x, y, th = poses[i, 0], poses[i, 1], poses[i, 2]
        c, s = math.cos(th), math.sin(th)
        for j in range(points.shape[0]):
            dx, dy = points[j, 0] - x, points[j, 1] - y
            u, w = c * dx + s * dy, abs(c * dy - s * dx)  # along and across the car
            ex = max(max(-rear - u, u - front), 0.0)
            ey = max(w - half_width, 0.0)
            if ex == 0.0 and ey == 0.0:  # inside: minus the depth to the nearest edge
                d = -min(min(u + rear, front - u), half_width - w)
            else:
                d = math.sqrt(ex * ex + ey * ey)
            if d < best:
                best = d
    return best


def rectangle_clearance(poses: np.ndarray, points: np.ndarray, rear: float, front: float, half_width: float
                        ) -> float:
    """Smallest distance between a car rectangle ([-rear, front] x [-hw, hw] around (x, y), heading theta) at
    each of `poses` (n, 3+) and `points` (k, 2); minus the depth of the deepest point inside (inf: no points)."""
    return float(_rectangle_clearance(np.ascontiguousarray(poses[:, :3], dtype=float),
                                      np.ascontiguousarray(points, dtype=float), rear, front, half_width))


class ClosedLoop:
    """Rollouts of Pure Pursuit (lookahead `lookahead` m) on the kinematic bicycle `vehicle` in the car frame."""

    def __init__(self, vehicle: VehicleParams, lookahead: float, time_s: float, dt: float, step_s: float):
        self.vehicle = vehicle
        self.lookahead, self.dt = float(lookahead), float(dt)
        self.n = max(1, int(round(time_s / dt)))
        self.carry = min(self.n, max(1, int(round(step_s / dt))))  # substeps to the next planning step
        self._out = np.empty((self.n, 8))
        self._state = np.zeros(6)
        self.rear = vehicle.rear_overhang
        self.front = vehicle.length - self.rear
        self.half_width = 0.5 * vehicle.width
        self.reset()

    def reset(self) -> None:
        self.v, self.steer = 0.0, 0.0  # the car's state at the next planning step (estimated)

    def rollout(self, path: np.ndarray, offsets: np.ndarray, speed: float, v0: float | None = None) -> np.ndarray:
        """Rows (n, 8) [x, y, theta, v, steer, ...] of the car driving the modified path of car-frame horizon
        `path` (H, 2) and `offsets` (H,) at `speed`, from the origin heading along x."""
        horizon = np.column_stack([path, np.full(len(path), float(speed)), path_heading(path)])
        p = self.vehicle
        s = self._state
        s[:] = 0.0
        s[3] = self.v if v0 is None else v0
        s[4] = self.steer
        ok = pure_pursuit_substeps(modified_path(horizon, offsets), self.n, s, self._out, p.wheelbase, p.max_steer,
                                   self.lookahead, 0.0, 0.0, 0.0, math.nan, p.max_steer, p.max_steer_rate,
                                   p.max_accel, p.v_min, p.v_max, p.wheelbase, 20.0, self.dt)
        if not ok:  # a degenerate path (repeated points): the car stays where it is
            self._out[:] = 0.0
        return self._out

    def clearance(self, rows: np.ndarray, points: np.ndarray) -> float:
        return rectangle_clearance(rows, points, self.rear, self.front, self.half_width)

    def advance(self, rows: np.ndarray) -> None:
        """The chosen plan's rollout: where its speed and steering stand at the next planning step."""
        row = rows[self.carry - 1]
        self.v, self.steer = float(row[3]), float(row[4])

    def pick(self, order: np.ndarray, A: np.ndarray, path: np.ndarray, points: np.ndarray, speed: float,
             margin: float, v0: float | None = None) -> tuple[int, float, int]:
        """The first candidate of `order` whose rollout clears `points` by `margin`, else the one that clears
        them most (the earlier on ties); (index, its clearance, rollouts run). Updates the carried state."""
        best, best_clear, best_rows, n = int(order[0]), -math.inf, None, 0
        for k in order:
            rows = self.rollout(path, A[k], speed, v0)
            c = self.clearance(rows, points)
            n += 1
            if c > best_clear:
                best, best_clear, best_rows = int(k), c, rows.copy()
            if c >= margin:
                break
        self.advance(best_rows)
        return best, best_clear, n
