"""The env's substeps of Pure Pursuit on either model, compiled (numba): the hot loop of the env.

Per planning step the env runs `substeps` (10 at the defaults) of: the controller's command from the car's
state, the model's step, then the world's footprint query. The first two depend only on the path and the car,
never on the world (a contact ends the episode), so this module runs all of them in one compiled call and the
env queries the world pose by pose afterwards (`PathPlanningEnv.step`); the opponents' cars likewise
(envs/opponents.py).

`pure_pursuit_substeps` is `PurePursuit.control` (controllers/base.py, controllers/pure_pursuit.py, with
`Polyline.project` and `circle_exit` of pwl/core/geometry.py) followed by `BicycleModel.step` (envs/vehicle.py),
written out with the same float operations in the same order: the results equal the Python classes' bit for bit
(tests/test_fast_substeps.py), so an experiment gives the same episodes.csv with or without it.
`single_track_substeps` runs the single-track model's own compiled step (envs/single_track_kernel.py). The Python
loop runs every other case (other controllers, sensor delays and actuation errors, recorded frames, a path with
repeated points); `PWL_JIT=0` in the environment makes it run every case.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from envs.single_track_kernel import P_LR
from envs.single_track_kernel import step as st_step

# The columns of a substep row: the car's state after the substep, its peak lateral acceleration so far,
# and the lookahead point the controller aimed at.
COLUMNS = ("x", "y", "theta", "v", "steer", "max_lat_accel", "lookahead_x", "lookahead_y")


@numba.njit(cache=True, nogil=True)
def _segments(path):
    """`Polyline`'s segment lists of `path` (m, 4): (ok, dx, dy, len^2, mid x, mid y, half length); ok False
    when a segment has length^2 <= 1e-16 or NaN, which `Polyline` treats apart (drop_repeated_points)."""
    n_seg = path.shape[0] - 1
    dxs, dys, len2s = np.empty(max(n_seg, 0)), np.empty(max(n_seg, 0)), np.empty(max(n_seg, 0))
    mxs, mys, halves = np.empty(max(n_seg, 0)), np.empty(max(n_seg, 0)), np.empty(max(n_seg, 0))
    ok = n_seg >= 1
    for i in range(n_seg):
        a, b = path[i + 1, 0] - path[i, 0], path[i + 1, 1] - path[i, 1]
        l2 = a * a + b * b
        if not l2 > 1e-16:  # also NaN
            ok = False
            break
        dxs[i], dys[i], len2s[i] = a, b, l2
        mxs[i], mys[i], halves[i] = path[i, 0] + 0.5 * a, path[i, 1] + 0.5 * b, 0.5 * math.sqrt(l2)
    return ok, dxs, dys, len2s, mxs, mys, halves


@numba.njit(cache=True, nogil=True)
def _pursuit(path, dxs, dys, len2s, mxs, mys, halves, x, y, th, v, wheelbase, max_steer, lookahead, la_min,
             la_max, la_gain, speed):
    """`PurePursuit.control` at (x, y, th, v): (steering command, speed command, lookahead x, y)."""
    px, py, pv = path[:, 0], path[:, 1], path[:, 2]
    m = path.shape[0]
    n_seg = m - 1
    # Polyline.project
    best_i, best_t, best_d2 = 0, 0.0, math.inf
    reach = math.inf
    for i in range(n_seg):
        qx, qy, r = mxs[i] - x, mys[i] - y, reach + halves[i]
        if qx * qx + qy * qy > r * r:
            continue
        t = ((x - px[i]) * dxs[i] + (y - py[i]) * dys[i]) / len2s[i]
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        ex, ey = px[i] + t * dxs[i] - x, py[i] + t * dys[i] - y
        d2 = ex * ex + ey * ey
        if d2 < best_d2:
            best_i, best_t, best_d2 = i, t, d2
            reach = math.sqrt(d2) + 1e-6
    i, t = best_i, best_t
    # the lookahead distance
    if lookahead > 0.0:
        la = lookahead
    else:
        la = la_gain * (v if v > 0.0 else -v)
        la = la_min if la < la_min else (la_max if la > la_max else la)
    if best_d2 >= la * la:  # farther from the path than the lookahead: head for the path
        lx, ly = px[i] + t * dxs[i], py[i] + t * dys[i]
    else:  # Polyline.circle_exit
        r2 = la * la
        lx, ly = px[m - 1], py[m - 1]
        for j in range(i, n_seg):
            ex, ey = px[j + 1] - x, py[j + 1] - y
            if ex * ex + ey * ey >= r2:
                fx, fy = px[j] - x, py[j] - y
                ddx, ddy = dxs[j], dys[j]
                a = len2s[j]
                b = fx * ddx + fy * ddy
                c = fx * fx + fy * fy - r2
                q = b * b - a * c
                q = 0.0 if 0.0 > q else q
                s = (-b + math.sqrt(q)) / a
                lo = t if j == i else 0.0
                s = lo if lo > s else s
                s = 1.0 if 1.0 < s else s
                lx, ly = px[j] + s * ddx, py[j] + s * ddy
                break
    # steering_to (eq. 7), clipped there and again in control
    ddx, ddy = lx - x, ly - y
    d2 = ddx * ddx + ddy * ddy
    if d2 < 1e-12:
        cmd = 0.0
    else:
        y_c = -math.sin(th) * ddx + math.cos(th) * ddy
        cmd = math.atan(2.0 * wheelbase * y_c / d2)
        cmd = -max_steer if -max_steer > cmd else cmd
        cmd = max_steer if max_steer < cmd else cmd
    cmd = -max_steer if -max_steer > cmd else cmd
    cmd = max_steer if max_steer < cmd else cmd
    speed_des = speed if speed == speed else pv[i] + t * (pv[i + 1] - pv[i])
    return cmd, speed_des, lx, ly


@numba.njit(cache=True, nogil=True)
def pure_pursuit_substeps(path, n, state, out, wheelbase, max_steer, lookahead, la_min, la_max, la_gain, speed,
                          p_max_steer, max_steer_rate, max_accel, v_min, v_max, p_wheelbase, speed_gain, dt):
    """`n` substeps from `state` (x, y, theta, v, steer, max_lat_accel) along `path` (m, 4: x, y, v, theta),
    each row of `out` (n, 8) the state after it (`COLUMNS`). False (and `out` untouched) when `_segments`
    is not ok (the caller takes the Python path).

    Controller: `wheelbase`, `max_steer` (its vehicle), `lookahead` > 0 a distance or else the schedule
    clip(`la_gain` x |v|, `la_min`, `la_max`), `speed` the command or NaN for the path's speed. Model: the
    other parameters (envs/vehicle.py)."""
    ok, dxs, dys, len2s, mxs, mys, halves = _segments(path)
    if not ok:
        return False
    x, y, th, v, steer, max_lat = state[0], state[1], state[2], state[3], state[4], state[5]
    for k in range(n):
        cmd, speed_des, lx, ly = _pursuit(path, dxs, dys, len2s, mxs, mys, halves, x, y, th, v, wheelbase,
                                          max_steer, lookahead, la_min, la_max, la_gain, speed)
        # ---- BicycleModel.step
        lim = p_max_steer
        cmd = -lim if -lim > cmd else cmd
        cmd = lim if lim < cmd else cmd
        max_dsteer = max_steer_rate * dt
        dsteer = cmd - steer
        dsteer = -max_dsteer if -max_dsteer > dsteer else dsteer
        steer += max_dsteer if max_dsteer < dsteer else dsteer
        speed_des = v_min if v_min > speed_des else speed_des
        speed_des = v_max if v_max < speed_des else speed_des
        lim = max_accel
        accel = speed_gain * (speed_des - v)
        accel = -lim if -lim > accel else accel
        accel = lim if lim < accel else accel
        if abs(accel * dt) > abs(speed_des - v):
            accel = (speed_des - v) / dt
        kappa = math.tan(steer) / p_wheelbase
        h = 0.5 * dt
        v2 = v + accel * h
        v4 = v + accel * dt
        w1 = v * kappa
        lat = (v * v if v * v > v4 * v4 else v4 * v4) * (kappa if kappa > 0.0 else -kappa)
        if lat > max_lat:
            max_lat = lat
        w2 = v2 * kappa
        th2 = th + h * w1
        th3 = th + h * w2
        th4 = th + dt * w2
        c2, c3 = math.cos(th2), math.cos(th3)
        s2, s3 = math.sin(th2), math.sin(th3)
        x = x + dt / 6.0 * (v * math.cos(th) + 2.0 * (v2 * c2) + 2.0 * (v2 * c3) + v4 * math.cos(th4))
        y = y + dt / 6.0 * (v * math.sin(th) + 2.0 * (v2 * s2) + 2.0 * (v2 * s3) + v4 * math.sin(th4))
        th = th + dt / 6.0 * (w1 + 2.0 * w2 + 2.0 * w2 + v4 * kappa)
        th = math.pi - (math.pi - th) % (2.0 * math.pi)
        v4 = v_min if v_min > v4 else v4
        v = v_max if v_max < v4 else v4
        row = out[k]
        row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7] = x, y, th, v, steer, max_lat, lx, ly
    return True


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
