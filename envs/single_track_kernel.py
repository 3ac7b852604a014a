"""One substep of the single-track model (envs/single_track.py), compiled with numba: `SingleTrackModel.step` calls
`step`, and so do the env's compiled substeps (envs/fast_substeps.py). The model's parameters travel as one
float array (`params`, indices `P_*`).

The RK4 on [x_cg, y_cg, delta, v, psi, r, beta] with the inputs held, in two forms: the common case written out
(linear tyres, one RK4 step, no constraint active: r' = c3 d - c2 beta - c1 r / v, beta' = (kf d - c5 beta) / v +
(c4 / v^2 - 1) r, the loads affine in the acceleration), and otherwise `_splits` equal RK4 steps of `_rates`
(CommonRoad's constraints, its kinematic blend below KINEMATIC_BELOW, linear or Pacejka tyres).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import math

import llvmlite.binding
import numba
import numpy as np

KINEMATIC_BELOW = 0.1  # |v| (m/s) under which CommonRoad's ST switches to its kinematic model
RK4_LIMIT = 2.0  # largest |lambda| dt per RK4 step (RK4 is stable to 2.78 on the negative real axis)

# C's pow, as CPython's float ** calls it: numba's own `**` and math.pow become x * x for an exponent of 2,
# which differs from pow(x, 2.0) in the last bit for ~0.1 % of floats. libm's pow under a name of its own,
# which LLVM does not know (so does not simplify) and the on-disk cache can refer to.
_libm = ctypes.CDLL(ctypes.util.find_library("m"))
llvmlite.binding.add_symbol("pwl_libm_pow", ctypes.cast(_libm.pow, ctypes.c_void_p).value)
_c_pow = numba.types.ExternalFunction("pwl_libm_pow", numba.types.float64(numba.types.float64, numba.types.float64))

# The model's parameters as one array: the indices (`params` fills it).
(P_MAX_STEER, P_STEER_RATE, P_V_MIN, P_V_MAX, P_MAX_ACCEL, P_SPEED_GAIN, P_DT, P_LF, P_LR, P_KF0, P_KF1, P_KR0,
 P_KR1, P_MF0, P_MF1, P_MR0, P_MR1, P_M_I, P_FAST, P_V_TOP, P_LINEAR, P_PACEJKA, P_V_SWITCH, P_FB, P_FC, P_FD,
 P_FE, P_RB, P_RC, P_RD, P_RE) = range(31)


@numba.njit(cache=True, nogil=True)
def coefficients(prm, a):
    """(kf, c1, ..., c5) of the common case at acceleration a: the front and rear lateral force per unit mass
    and slip angle kf, kr (with the load transfer of a) and their combinations."""
    lf, lr, mi = prm[P_LF], prm[P_LR], prm[P_M_I]
    kf, kr = prm[P_KF0] + prm[P_KF1] * a, prm[P_KR0] + prm[P_KR1] * a
    return kf, mi * (lf * lf * kf + lr * lr * kr), mi * (lf * kf - lr * kr), mi * lf * kf, lr * kr - lf * kf, kf + kr


@numba.njit(cache=True, nogil=True)
def splits(prm, v):
    """RK4 steps for a substep at speed `v`: the largest |eigenvalue| of the (r, beta) Jacobian of the dynamic
    rates (tyre slopes at zero slip, either sign of full load transfer) times the step <= RK4_LIMIT."""
    dt, amax = prm[P_DT], prm[P_MAX_ACCEL]
    v = abs(v) - amax * dt
    if v < KINEMATIC_BELOW:
        v = KINEMATIC_BELOW
    worst = 0.0
    for sign in (1.0, -1.0):
        _, c1, c2, _, c4, c5 = coefficients(prm, amax if sign > 0.0 else -amax)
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
    """(delta', v', psi', r', beta', course angle - psi) at a state, inputs held: CommonRoad's `derivatives` in
    the fast form (constraints inline, the loads as affine functions of the acceleration)."""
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
def step(prm, x, y, th, v, d, r, b, xc, yc, max_lat, max_slip, steer_des, speed_des):
    """One substep towards (steer_des, speed_des) from the rear-axle pose (x, y, th) with its centre of gravity
    (xc, yc), speed v, wheel angle d, yaw rate r, slip angle b: the new (x, y, th, v, d, r, b, xc, yc,
    max_lat, max_slip), the last two the running maxima of |v r| and |b|."""
    lr, dt = prm[P_LR], prm[P_DT]
    slim, rate = prm[P_MAX_STEER], prm[P_STEER_RATE]
    v_min, v_max, lim = prm[P_V_MIN], prm[P_V_MAX], prm[P_MAX_ACCEL]
    fast, v_top, linear = prm[P_FAST], prm[P_V_TOP], prm[P_LINEAR] > 0.0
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
        kf, c1, c2, c3, c4, c5 = coefficients(prm, accel)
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
        m = 1 if lo >= fast or -hi >= fast else splits(prm, v)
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
    return x, y, th, v, d, r, b, xc, yc, max_lat, max_slip


def params(p, sp, speed_gain: float, dt: float, gravity: float) -> np.ndarray:
    """The parameter array of `step` from the car's `VehicleParams` p and the model's `SingleTrackParams` sp."""
    L = p.lf + p.lr
    pacejka = sp.tyre == "pacejka"
    # front / rear lateral force per unit mass and per unit slip angle: k0 + k1 * a (a: the acceleration)
    cf = sp.front.B * sp.front.C * sp.front.D if pacejka else sp.C_Sf  # slope at alpha = 0
    cr = sp.rear.B * sp.rear.C * sp.rear.D if pacejka else sp.C_Sr
    prm = np.zeros(31)
    prm[[P_MAX_STEER, P_STEER_RATE, P_V_MIN, P_V_MAX, P_MAX_ACCEL, P_SPEED_GAIN, P_DT, P_LF, P_LR]] = (
        p.max_steer, p.max_steer_rate, p.v_min, p.v_max, p.max_accel, speed_gain, dt, p.lf, p.lr)
    prm[[P_KF0, P_KF1, P_KR0, P_KR1]] = (sp.mu * cf * gravity * p.lr / L, -sp.mu * cf * sp.h / L,
                                         sp.mu * cr * gravity * p.lf / L, sp.mu * cr * sp.h / L)
    # mu x load per unit mass (pacejka)
    prm[[P_MF0, P_MF1, P_MR0, P_MR1]] = (sp.mu * gravity * p.lr / L, -sp.mu * sp.h / L, sp.mu * gravity * p.lf / L,
                                         sp.mu * sp.h / L)
    prm[P_M_I] = sp.m / sp.I_z
    # below v_top no acceleration constraint acts (v_switch, v_max): the common case of `step`
    prm[[P_V_TOP, P_LINEAR, P_PACEJKA, P_V_SWITCH]] = (min(sp.v_switch, p.v_max * (1.0 - 1e-12)), float(not pacejka),
                                                      float(pacejka), sp.v_switch)
    prm[[P_FB, P_FC, P_FD, P_FE, P_RB, P_RC, P_RD, P_RE]] = (sp.front.B, sp.front.C, sp.front.D, sp.front.E,
                                                             sp.rear.B, sp.rear.C, sp.rear.D, sp.rear.E)
    v = 0.5  # a speed above which one RK4 step of dt is stable for any acceleration
    while splits(prm, v) > 1 and v < 1e4:
        v *= 1.25
    prm[P_FAST] = v
    return prm
