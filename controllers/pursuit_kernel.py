"""Pure Pursuit in closed loop with the kinematic bicycle, compiled (numba): the controller's math of
controllers/pure_pursuit.py (with `Polyline.project` and `circle_exit` of pwl/core/geometry.py) followed by
`BicycleModel.step` (envs/vehicle.py), written out with the same float operations in the same order.

Two callers run this one kernel: the env's substeps (envs/fast_substeps.py: the results equal the Python
classes' bit for bit, tests/test_fast_substeps.py) and the lattice's closed-loop check (agents/closed_loop.py:
where a Pure Pursuit car on a candidate plan actually drives).
"""
from __future__ import annotations

import math

import numba
import numpy as np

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
