"""The env's substeps of Pure Pursuit on either model, compiled (numba): the hot loop of the env.

Per planning step the env runs `substeps` (10 at the defaults) of: the controller's command from the car's
state, the model's step, then the world's footprint query. The first two depend only on the path and the car,
never on the world (a contact ends the episode), so this module runs all of them in one compiled call and the
env queries the world pose by pose afterwards (`PathPlanningEnv.step`); the opponents' cars likewise
(envs/opponents.py).

`pure_pursuit_substeps` (controllers/pursuit_kernel.py, shared with the lattice's closed-loop check) is
`PurePursuit.control` followed by `BicycleModel.step`, written out with the same float operations in the same
order: the results equal the Python classes' bit for bit (tests/test_fast_substeps.py), so an experiment gives
the same episodes.csv with or without it.
`single_track_substeps` runs the single-track model's own compiled step (envs/single_track_kernel.py). The Python
loop runs every other case (other controllers, sensor delays and actuation errors, recorded frames, a path with
repeated points); `PWL_JIT=0` in the environment makes it run every case.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from controllers.pursuit_kernel import COLUMNS, _pursuit, _segments, pure_pursuit_substeps
from envs.single_track_kernel import P_LR
from envs.single_track_kernel import step as st_step

ST_COLUMNS = COLUMNS + ("yaw_rate", "slip_angle", "max_slip_angle", "x_cg", "y_cg")


@numba.njit(cache=True, nogil=True)
def single_track_substeps(path, n, state, out, wheelbase, max_steer, lookahead, la_min, la_max, la_gain, speed,
                          prm):
    """`pure_pursuit_substeps` on the single-track model (envs/single_track_kernel.py `step`): `state` (x, y, theta,
    v, steer, yaw_rate, slip_angle, max_lat_accel, max_slip_angle, cg_known, x_cg, y_cg), rows `ST_COLUMNS`."""
    ok, dxs, dys, len2s, mxs, mys, halves = _segments(path)
    if not ok:
        return False
    x, y, th, v, d = state[0], state[1], state[2], state[3], state[4]
    r, b, max_lat, max_slip = state[5], state[6], state[7], state[8]
    if state[9] > 0.0:
        xc, yc = state[10], state[11]
    else:
        lr = prm[P_LR]
        xc, yc = x + lr * math.cos(th), y + lr * math.sin(th)
    for k in range(n):
        steer_des, speed_des, lx, ly = _pursuit(path, dxs, dys, len2s, mxs, mys, halves, x, y, th, v, wheelbase,
                                                max_steer, lookahead, la_min, la_max, la_gain, speed)
        x, y, th, v, d, r, b, xc, yc, max_lat, max_slip = st_step(prm, x, y, th, v, d, r, b, xc, yc, max_lat,
                                                                  max_slip, steer_des, speed_des)
        row = out[k]
        row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7] = x, y, th, v, d, max_lat, lx, ly
        row[8], row[9], row[10], row[11], row[12] = r, b, max_slip, xc, yc
    return True


def _controller_args(controller) -> tuple:
    """Pure Pursuit's arguments of the kernels: wheelbase, max_steer, lookahead (or 0 and its schedule), speed."""
    la = controller.params.lookahead
    fixed = la.__class__ is float
    return (float(controller.vehicle.wheelbase), float(controller.vehicle.max_steer),
            la if fixed else 0.0, 0.0 if fixed else la.min, 0.0 if fixed else la.max, 0.0 if fixed else la.gain,
            math.nan if controller.params.speed is None else float(controller.params.speed))


class PurePursuitSubsteps:
    """The compiled substeps for one env's controller and kinematic model (their parameters read once)."""

    def __init__(self, controller, model, substeps: int):
        self._args = _controller_args(controller)
        p = model.p
        self._model_args = (p.max_steer, p.max_steer_rate, p.max_accel, p.v_min, p.v_max, p.wheelbase,
                            model.speed_gain, model.dt)
        self.n = int(substeps)
        self._state = np.empty(6)
        self._out = np.empty((self.n, len(COLUMNS)))
        self.clear = np.zeros(self.n, dtype=np.bool_)  # World.clear_substeps' flags of the last run
        self.margin = np.zeros(self.n)  # ... and its margins

    @property
    def out(self) -> np.ndarray:
        """The last run's rows as an array (n, columns): x, y, theta first."""
        return self._out

    def run(self, path: np.ndarray, model) -> list[list[float]] | None:
        """The substep rows (`COLUMNS`) from the model's state along `path`, or None (the Python path)."""
        s = self._state
        s[0], s[1], s[2], s[3], s[4], s[5] = model.x, model.y, model.theta, model.v, model.steer, model.max_lat_accel
        if not pure_pursuit_substeps(path, self.n, s, self._out, *self._args, *self._model_args):
            return None
        return self._out.tolist()

    def set_model(self, model, row) -> None:
        """The model as the substep of `row` left it."""
        model.x, model.y, model.theta, model.v, model.steer, model.max_lat_accel = row[:6]

    def box_clearance(self, world, count: int, lowest: float, near: float = 1.5) -> float:
        """`world.min_clearance_along` of the first `count` substep poses of the last `run`."""
        return world.min_clearance_along(self._out[:count, :3], lowest, near)


class SingleTrackSubsteps(PurePursuitSubsteps):
    """The compiled substeps of Pure Pursuit on the single-track model (`single_track_substeps`)."""

    def __init__(self, controller, model, substeps: int):
        super().__init__(controller, model, substeps)
        self._prm = model._prm
        self._state = np.empty(12)
        self._out = np.empty((self.n, len(ST_COLUMNS)))

    def run(self, path: np.ndarray, model) -> list[list[float]] | None:
        s, pose = self._state, model._pose
        s[:9] = (model.x, model.y, model.theta, model.v, model.steer, model.yaw_rate, model.slip_angle,
                 model.max_lat_accel, model.max_slip_angle)
        known = pose is not None and pose[0] == model.x and pose[1] == model.y and pose[2] == model.theta
        s[9:] = (1.0, pose[3], pose[4]) if known else (0.0, 0.0, 0.0)
        if not single_track_substeps(path, self.n, s, self._out, *self._args, self._prm):
            return None
        return self._out.tolist()

    def set_model(self, model, row) -> None:
        model.x, model.y, model.theta, model.v, model.steer, model.max_lat_accel = row[:6]
        model.yaw_rate, model.slip_angle, model.max_slip_angle = row[8:11]
        model._pose = (row[0], row[1], row[2], row[11], row[12])
