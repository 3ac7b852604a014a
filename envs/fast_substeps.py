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

import ctypes
import ctypes.util
import math

import llvmlite.binding
import numba
import numpy as np

from envs.single_track import KINEMATIC_BELOW, RK4_LIMIT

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


# C's pow, as CPython's float ** calls it: numba's own `**` and math.pow become x * x for an exponent of 2,
# which differs from pow(x, 2.0) in the last bit for ~0.1 % of floats. libm's pow under a name of its own,
# which LLVM does not know (so does not simplify) and the on-disk cache can refer to.
_libm = ctypes.CDLL(ctypes.util.find_library("m"))
llvmlite.binding.add_symbol("pwl_libm_pow", ctypes.cast(_libm.pow, ctypes.c_void_p).value)
_c_pow = numba.types.ExternalFunction("pwl_libm_pow", numba.types.float64(numba.types.float64, numba.types.float64))

# SingleTrackModel's parameters as one array (`SingleTrackSubsteps`): the indices.
(P_MAX_STEER, P_STEER_RATE, P_V_MIN, P_V_MAX, P_MAX_ACCEL, P_SPEED_GAIN, P_DT, P_LF, P_LR, P_KF0, P_KF1, P_KR0,
 P_KR1, P_MF0, P_MF1, P_MR0, P_MR1, P_M_I, P_FAST, P_V_TOP, P_LINEAR, P_PACEJKA, P_V_SWITCH, P_FB, P_FC, P_FD,
 P_FE, P_RB, P_RC, P_RD, P_RE) = range(31)
ST_COLUMNS = COLUMNS + ("yaw_rate", "slip_angle", "max_slip_angle", "x_cg", "y_cg")


@numba.njit(cache=True, nogil=True)
def _coefficients(prm, a):
    """`SingleTrackModel._coefficients`: (kf, c1, ..., c5) at acceleration a."""
    lf, lr, mi = prm[P_LF], prm[P_LR], prm[P_M_I]
    kf, kr = prm[P_KF0] + prm[P_KF1] * a, prm[P_KR0] + prm[P_KR1] * a
    return kf, mi * (lf * lf * kf + lr * lr * kr), mi * (lf * kf - lr * kr), mi * lf * kf, lr * kr - lf * kf, kf + kr


@numba.njit(cache=True, nogil=True)
def _splits(prm, v):
    """`SingleTrackModel._splits`."""
    dt, amax = prm[P_DT], prm[P_MAX_ACCEL]
    v = abs(v) - amax * dt
    if v < KINEMATIC_BELOW:
        v = KINEMATIC_BELOW
    worst = 0.0
    for sign in (1.0, -1.0):
        _, c1, c2, _, c4, c5 = _coefficients(prm, amax if sign > 0.0 else -amax)
        a11, a12, a21, a22 = -c1 / v, -c2, c4 / (v * v) - 1.0, -c5 / v
        half_tr, det = 0.5 * (a11 + a22), a11 * a22 - a12 * a21
        w = abs(half_tr) + math.sqrt(abs(half_tr * half_tr - det))
        worst = w if w > worst else worst
    k = math.ceil(worst * dt / RK4_LIMIT)
    return k if k > 1 else 1


@numba.njit(cache=True, nogil=True)
def _magic(alpha, B, C, D, E):
    ba = B * alpha
    return D * math.sin(C * math.atan(ba - E * (ba - math.atan(ba))))


@numba.njit(cache=True, nogil=True)
def _rates(prm, d, v, r, b, sv, a):
    """`SingleTrackModel._rates`: (delta', v', psi', r', beta', course angle - psi)."""
    lim = prm[P_MAX_STEER]
    if (d <= -lim and sv <= 0.0) or (d >= lim and sv >= 0.0):
        sv = 0.0
    amax = prm[P_MAX_ACCEL]
    pos = amax * prm[P_V_SWITCH] / v if v > prm[P_V_SWITCH] else amax
    if (v <= prm[P_V_MIN] and a <= 0.0) or (v >= prm[P_V_MAX] and a >= 0.0):
        a = 0.0
    elif a <= -amax:
        a = -amax
    elif a >= pos:
        a = pos
    lf, lr = prm[P_LF], prm[P_LR]
    if (v if v > 0.0 else -v) < KINEMATIC_BELOW:
        L = lf + lr
        t = math.tan(d)
        cd = math.cos(d)
        beta_ks = math.atan(t * lr / L)
        d_beta = (lr * sv) / (L * _c_pow(cd, 2.0) * (1 + _c_pow(_c_pow(t, 2.0) * lr / L, 2.0)))
        cb, sb = math.cos(b), math.sin(b)
        dd_psi = 1 / L * (a * cb * t - v * sb * d_beta * t + v * cb * sv / _c_pow(cd, 2.0))
        return sv, a, v * math.cos(beta_ks) * t / L, dd_psi, d_beta, beta_ks
    inv = 1.0 / v
    alpha_f = d - b - lf * r * inv
    alpha_r = lr * r * inv - b
    if prm[P_PACEJKA] > 0.0:
        f_f = (prm[P_MF0] + prm[P_MF1] * a) * _magic(alpha_f, prm[P_FB], prm[P_FC], prm[P_FD], prm[P_FE])
        f_r = (prm[P_MR0] + prm[P_MR1] * a) * _magic(alpha_r, prm[P_RB], prm[P_RC], prm[P_RD], prm[P_RE])
    else:
        f_f = (prm[P_KF0] + prm[P_KF1] * a) * alpha_f
        f_r = (prm[P_KR0] + prm[P_KR1] * a) * alpha_r
    return sv, a, r, prm[P_M_I] * (lf * f_f - lr * f_r), (f_f + f_r) * inv - r, b


@numba.njit(cache=True, nogil=True)
def single_track_substeps(path, n, state, out, wheelbase, max_steer, lookahead, la_min, la_max, la_gain, speed,
                          prm):
    """`pure_pursuit_substeps` on `SingleTrackModel.step` (envs/single_track.py): `state` (x, y, theta, v,
    steer, yaw_rate, slip_angle, max_lat_accel, max_slip_angle, cg_known, x_cg, y_cg), rows `ST_COLUMNS`."""
    ok, dxs, dys, len2s, mxs, mys, halves = _segments(path)
    if not ok:
        return False
    x, y, th, v, d = state[0], state[1], state[2], state[3], state[4]
    r, b, max_lat, max_slip = state[5], state[6], state[7], state[8]
    lr, dt = prm[P_LR], prm[P_DT]
    if state[9] > 0.0:
        xc, yc = state[10], state[11]
    else:
        xc, yc = x + lr * math.cos(th), y + lr * math.sin(th)
    slim, rate = prm[P_MAX_STEER], prm[P_STEER_RATE]
    v_min, v_max, lim = prm[P_V_MIN], prm[P_V_MAX], prm[P_MAX_ACCEL]
    fast, v_top, linear = prm[P_FAST], prm[P_V_TOP], prm[P_LINEAR] > 0.0
    for k in range(n):
        steer_des, speed_des, lx, ly = _pursuit(path, dxs, dys, len2s, mxs, mys, halves, x, y, th, v, wheelbase,
                                                max_steer, lookahead, la_min, la_max, la_gain, speed)
        # ---- SingleTrackModel.step
        steer_des = -slim if -slim > steer_des else steer_des
        steer_des = slim if slim < steer_des else steer_des
        sv = (steer_des - d) / dt
        sv = -rate if -rate > sv else sv
        sv = rate if rate < sv else sv
        speed_des = v_min if v_min > speed_des else speed_des
        speed_des = v_max if v_max < speed_des else speed_des
        accel = prm[P_SPEED_GAIN] * (speed_des - v)
        accel = -lim if -lim > accel else accel
        accel = lim if lim < accel else accel
        if abs(accel * dt) > abs(speed_des - v):
            accel = (speed_des - v) / dt
        psi = th
        v_end, d_end = v + accel * dt, d + sv * dt
        if v < v_end:
            lo, hi = v, v_end
        else:
            lo, hi = v_end, v
        if linear and lo >= fast and hi <= v_top and (sv == 0.0 or (-slim < d < slim and -slim < d_end < slim)):
            kf, c1, c2, c3, c4, c5 = _coefficients(prm, accel)
            hh = 0.5 * dt
            vb, dm = v + hh * accel, d + hh * sv
            i1, i2, i4 = 1.0 / v, 1.0 / vb, 1.0 / v_end
            q1, q2, q4 = c4 * i1 * i1 - 1.0, c4 * i2 * i2 - 1.0, c4 * i4 * i4 - 1.0
            r1 = c3 * d - c2 * b - c1 * i1 * r
            b1 = (kf * d - c5 * b) * i1 + q1 * r
            x1, y1 = v * math.cos(psi + b), v * math.sin(psi + b)
            rk, bk, pk = r1, b1, r
            sx, sy, sp, sr, sb = x1, y1, r, r1, b1
            for _ in range(2):
                rs, bs = r + hh * rk, b + hh * bk
                a = psi + hh * pk + bs
                rk = c3 * dm - c2 * bs - c1 * i2 * rs
                bk = (kf * dm - c5 * bs) * i2 + q2 * rs
                pk = rs
                sx += 2.0 * (vb * math.cos(a))
                sy += 2.0 * (vb * math.sin(a))
                sp += 2.0 * pk
                sr += 2.0 * rk
                sb += 2.0 * bk
            rs, bs = r + dt * rk, b + dt * bk
            a4 = psi + dt * pk + bs
            r4 = c3 * d_end - c2 * bs - c1 * i4 * rs
            b4 = (kf * d_end - c5 * bs) * i4 + q4 * rs
            w = dt / 6.0
            xc += w * (sx + v_end * math.cos(a4))
            yc += w * (sy + v_end * math.sin(a4))
            d += w * (6.0 * sv)
            v += w * (6.0 * accel)
            psi += w * (sp + rs)
            r += w * (sr + r4)
            b += w * (sb + b4)
        else:
            m = 1 if lo >= fast or -hi >= fast else _splits(prm, v)
            h = dt / m
            for _ in range(m):
                d1, v1, p1, r1, b1, e1 = _rates(prm, d, v, r, b, sv, accel)
                x1, y1 = v * math.cos(psi + e1), v * math.sin(psi + e1)
                hh = 0.5 * h
                va, psia = v + hh * v1, psi + hh * p1
                d2, v2, p2, r2, b2, e2 = _rates(prm, d + hh * d1, va, r + hh * r1, b + hh * b1, sv, accel)
                x2, y2 = va * math.cos(psia + e2), va * math.sin(psia + e2)
                vb, psib = v + hh * v2, psi + hh * p2
                d3, v3, p3, r3, b3, e3 = _rates(prm, d + hh * d2, vb, r + hh * r2, b + hh * b2, sv, accel)
                x3, y3 = vb * math.cos(psib + e3), vb * math.sin(psib + e3)
                vc, psic = v + h * v3, psi + h * p3
                d4, v4, p4, r4, b4, e4 = _rates(prm, d + h * d3, vc, r + h * r3, b + h * b3, sv, accel)
                x4, y4 = vc * math.cos(psic + e4), vc * math.sin(psic + e4)
                w = h / 6.0
                xc += w * (x1 + 2.0 * x2 + 2.0 * x3 + x4)
                yc += w * (y1 + 2.0 * y2 + 2.0 * y3 + y4)
                d += w * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
                v += w * (v1 + 2.0 * v2 + 2.0 * v3 + v4)
                psi += w * (p1 + 2.0 * p2 + 2.0 * p3 + p4)
                r += w * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
                b += w * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        th = math.pi - (math.pi - psi) % (2.0 * math.pi)
        x, y = xc - lr * math.cos(th), yc - lr * math.sin(th)
        lat = v * r
        lat = -lat if lat < 0.0 else lat
        if lat > max_lat:
            max_lat = lat
        ab = -b if b < 0.0 else b
        if ab > max_slip:
            max_slip = ab
        row = out[k]
        row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7] = x, y, th, v, d, max_lat, lx, ly
        row[8], row[9], row[10], row[11], row[12] = r, b, max_slip, xc, yc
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
        self._boxes_of: list | None = None  # the world's box list whose centres `_boxes` holds
        self._boxes = np.empty((0, 2))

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
        """`world.min_clearance_along` of the first `count` substep poses of the last `run`, compiled."""
        boxes = world._obstacle_xy
        if not boxes:
            return lowest
        if boxes is not self._boxes_of:  # a new layout: its centres as an array
            self._boxes_of, self._boxes = boxes, np.array(boxes, dtype=float).reshape(-1, 2)
        (hx, hy), mid = world._box_half, world._mid
        return box_clearance_along(self._out, count, self._boxes, lowest, near, world._gate_pad, world._half_len,
                                   world._half_w, mid, hx, hy, world._car_radius, world._box_radius)


class SingleTrackSubsteps(PurePursuitSubsteps):
    """The compiled substeps of Pure Pursuit on the single-track model (`single_track_substeps`)."""

    def __init__(self, controller, model, substeps: int):
        super().__init__(controller, model, substeps)
        p, sp = model.p, model.sp
        prm = np.zeros(31)
        prm[[P_MAX_STEER, P_STEER_RATE, P_V_MIN, P_V_MAX, P_MAX_ACCEL, P_SPEED_GAIN, P_DT, P_LF, P_LR]] = (
            p.max_steer, p.max_steer_rate, p.v_min, p.v_max, p.max_accel, model.speed_gain, model.dt, p.lf, p.lr)
        prm[[P_KF0, P_KF1, P_KR0, P_KR1, P_MF0, P_MF1, P_MR0, P_MR1, P_M_I]] = (
            model._kf0, model._kf1, model._kr0, model._kr1, model._mf0, model._mf1, model._mr0, model._mr1, model._m_I)
        prm[[P_FAST, P_V_TOP, P_LINEAR, P_PACEJKA, P_V_SWITCH]] = (
            model._fast, model._v_top, float(model._linear), float(model._pacejka), sp.v_switch)
        prm[[P_FB, P_FC, P_FD, P_FE, P_RB, P_RC, P_RD, P_RE]] = (
            sp.front.B, sp.front.C, sp.front.D, sp.front.E, sp.rear.B, sp.rear.C, sp.rear.D, sp.rear.E)
        self._prm = prm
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
