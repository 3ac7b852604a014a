"""The env's substeps of Pure Pursuit on the kinematic bicycle, compiled (numba): the hot loop of the plain env.

Per planning step the env runs `substeps` (10 at the defaults) of: the controller's command from the car's
state, the model's step, then the world's footprint query. The first two depend only on the path and the car,
never on the world (a contact ends the episode), so this module runs all of them in one compiled call and the
env queries the world pose by pose afterwards (`PathPlanningEnv.step`).

`pure_pursuit_substeps` is `PurePursuit.control` (controllers/base.py, controllers/pure_pursuit.py, with
`Polyline.project` and `circle_exit` of pwl/core/geometry.py) followed by `BicycleModel.step` (envs/vehicle.py),
written out with the same float operations in the same order: the results are equal to the Python classes' bit
for bit (tests/test_fast_substeps.py), so an experiment gives the same episodes.csv with or without it. The
Python classes stay the reference and run every other case (other controllers or models, sensor delays and
actuation errors, opponents, moving boxes, recorded frames, a path with repeated points). `PWL_JIT=0` in the
environment turns the compiled path off.
"""
from __future__ import annotations

import math

import numba
import numpy as np

# The columns of a substep row: the car's state after the substep, its peak lateral acceleration so far,
# and the lookahead point the controller aimed at.
COLUMNS = ("x", "y", "theta", "v", "steer", "max_lat_accel", "lookahead_x", "lookahead_y")


@numba.njit(cache=True, nogil=True)
def pure_pursuit_substeps(path, n, state, out, wheelbase, max_steer, lookahead, la_min, la_max, la_gain, speed,
                          p_max_steer, max_steer_rate, max_accel, v_min, v_max, p_wheelbase, speed_gain, dt):
    """`n` substeps from `state` (x, y, theta, v, steer, max_lat_accel) along `path` (m, 4: x, y, v, theta),
    each row of `out` (n, 8) the state after it (`COLUMNS`). False (and `out` untouched) when the path has a
    segment of length^2 <= 1e-16 or NaN, which `Polyline` treats apart (the caller takes the Python path).

    Controller: `wheelbase`, `max_steer` (its vehicle), `lookahead` > 0 a distance or else the schedule
    clip(`la_gain` x |v|, `la_min`, `la_max`), `speed` the command or NaN for the path's speed. Model: the
    other parameters (envs/vehicle.py)."""
    m = path.shape[0]
    n_seg = m - 1
    if n_seg < 1:
        return False
    px, py, pv = path[:, 0], path[:, 1], path[:, 2]
    dxs = np.empty(n_seg)
    dys = np.empty(n_seg)
    len2s = np.empty(n_seg)
    mxs = np.empty(n_seg)
    mys = np.empty(n_seg)
    halves = np.empty(n_seg)
    for i in range(n_seg):
        a, b = px[i + 1] - px[i], py[i + 1] - py[i]
        l2 = a * a + b * b
        if not l2 > 1e-16:  # also NaN
            return False
        dxs[i], dys[i], len2s[i] = a, b, l2
        mxs[i], mys[i], halves[i] = px[i] + 0.5 * a, py[i] + 0.5 * b, 0.5 * math.sqrt(l2)
    x, y, th, v, steer, max_lat = state[0], state[1], state[2], state[3], state[4], state[5]
    for k in range(n):
        # ---- PurePursuit.control: Polyline.project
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


@numba.njit(cache=True, nogil=True)
def box_clearance_along(poses, count, boxes, lowest, near, pad, half_len, half_w, mid, hx, hy, car_radius,
                        box_radius):
    """`World.min_clearance_along` over the first `count` rows (x, y, theta, ...) of `poses`, the boxes'
    centres `boxes` (m, 2): with `World._clearance_at` written out, the same floats."""
    for k in range(count):
        x, y, th = poses[k, 0], poses[k, 1], poses[k, 2]
        gate = (near if near < lowest else lowest) + pad
        gate2 = gate * gate
        near_box = False
        for j in range(boxes.shape[0]):
            dx, dy = boxes[j, 0] - x, boxes[j, 1] - y
            if dx * dx + dy * dy <= gate2:
                near_box = True
                break
        if not near_box:
            continue
        # World._clearance_at(x, y, th, near, below=lowest)
        c, s = math.cos(th), math.sin(th)
        a, b = half_len, half_w
        mx, my = x + c * mid, y + s * mid
        reach = (lowest if lowest < near else near) + car_radius + box_radius
        reach2 = reach * reach
        best = math.inf
        have_corners = False
        cx = np.empty(4)
        cy = np.empty(4)
        for j in range(boxes.shape[0]):
            ox, oy = boxes[j, 0], boxes[j, 1]
            dx, dy = ox - mx, oy - my
            if dx * dx + dy * dy > reach2:
                continue
            if not have_corners:
                have_corners = True
                for q in range(4):
                    u = a if q == 0 or q == 3 else -a
                    v = b if q < 2 else -b
                    cx[q], cy[q] = mx + c * u - s * v, my + s * u + c * v
            for q in range(4):
                ex, ey = abs(cx[q] - ox) - hx, abs(cy[q] - oy) - hy
                ex = ex if ex > 0.0 else 0.0
                ey = ey if ey > 0.0 else 0.0
                d2 = ex * ex + ey * ey
                if d2 < best:
                    best = d2
            for q in range(4):
                u = hx if q == 0 or q == 3 else -hx
                v = hy if q < 2 else -hy
                px, py = dx + u, dy + v
                ex, ey = abs(c * px + s * py) - a, abs(-s * px + c * py) - b
                ex = ex if ex > 0.0 else 0.0
                ey = ey if ey > 0.0 else 0.0
                d2 = ex * ex + ey * ey
                if d2 < best:
                    best = d2
        d = math.sqrt(best)
        lowest = d if d < lowest else lowest
    return lowest


class PurePursuitSubsteps:
    """The compiled substeps for one env's controller and model (their parameters read once)."""

    def __init__(self, controller, model, substeps: int):
        la = controller.params.lookahead
        fixed = la.__class__ is float
        self._args = (float(controller.vehicle.wheelbase), float(controller.vehicle.max_steer),
                      la if fixed else 0.0, 0.0 if fixed else la.min, 0.0 if fixed else la.max,
                      0.0 if fixed else la.gain,
                      math.nan if controller.params.speed is None else float(controller.params.speed))
        p = model.p
        self._model_args = (p.max_steer, p.max_steer_rate, p.max_accel, p.v_min, p.v_max, p.wheelbase,
                            model.speed_gain, model.dt)
        self.n = int(substeps)
        self._state = np.empty(6)
        self._out = np.empty((self.n, len(COLUMNS)))
        self._boxes_of: list | None = None  # the world's box list whose centres `_boxes` holds
        self._boxes = np.empty((0, 2))

    def run(self, path: np.ndarray, model) -> list[list[float]] | None:
        """The substep rows (`COLUMNS`) from the model's state along `path`, or None (the Python path)."""
        s = self._state
        s[0], s[1], s[2], s[3], s[4], s[5] = model.x, model.y, model.theta, model.v, model.steer, model.max_lat_accel
        if not pure_pursuit_substeps(path, self.n, s, self._out, *self._args, *self._model_args):
            return None
        return self._out.tolist()

    def box_clearance(self, world, count: int, lowest: float, near: float = 1.5) -> float:
        """`world.min_clearance_along` of the first `count` substep poses of the last `run`, compiled."""
        boxes = world._obstacle_xy
        if not boxes:
            return lowest
        if boxes is not self._boxes_of:  # a new layout: its centres as an array
            self._boxes_of, self._boxes = boxes, np.array(boxes, dtype=float).reshape(-1, 2)
        (hx, hy), mid = world._box_half, world._mid
        return box_clearance_along(self._out, count, self._boxes, lowest, near, world._gate_pad, world._half_len,
                                   world._half_w, mid, hx, hy, world._car_radius, world._box_radius)
