"""Dynamic single-track model of the car with tyre slip (`env.vehicle.model: single_track`, docs/design.md §4a).

The model is CommonRoad's ST model (Althoff & Würsching, "CommonRoad: Vehicle Models", 2020; the
`vehicle_dynamics_st` of the `commonroad-vehicle-models` package, which f1tenth_gym's `vehicle_dynamics_st`
follows): state at the centre of gravity

    x = [x_cg, y_cg, steering angle delta, speed v, yaw psi, yaw rate r, slip angle beta]

(v is the speed of the centre of gravity, along the heading psi + beta), inputs [steering velocity, longitudinal
acceleration], both bounded first by CommonRoad's `steering_constraints` and `acceleration_constraints` (the
positive acceleration falls as a_max v_switch / v above v_switch). Below |v| = 0.1 m/s the rates are CommonRoad's
kinematic blend (its `vehicle_dynamics_ks_cog` plus the yaw-rate and slip-angle derivatives it gives, formulas
kept as CommonRoad writes them). Above, the lateral tyre forces per unit mass are

    front F_f = mu C_Sf (g lr - a h) / L * alpha_f,   alpha_f = delta - beta - lf r / v
    rear  F_r = mu C_Sr (g lf + a h) / L * alpha_r,   alpha_r = -beta + lr r / v

(`tyre: linear`; L = lf + lr, the vertical loads with load transfer), and r' = m (lf F_f - lr F_r) / I_z,
beta' = (F_f + F_r) / v - r: exactly CommonRoad's equations, rearranged. `tyre: pacejka` replaces each force by
the magic formula mu F_z/m D sin(C atan(B alpha - E (B alpha - atan(B alpha)))) with the same slip angles and
loads (the form of ForzaETH's race_stack `system_identification/id_analyser/helpers/vehicle_dynamics.py`, there
with alpha = delta - atan((v_y + lf r) / v_x), which agrees with the ST slip angles to first order).

Defaults (`SingleTrackParams`): the F1TENTH parameters of f1tenth_gym (mu 1.0489, C_Sf 4.718, C_Sr 5.4562, h 0.074,
m 3.74, I_z 0.04712, v_switch 7.319; lf, lr, steering +-0.4189 rad at 3.2 rad/s and a_max 9.51 are
`VehicleParams`'). Pacejka defaults: ForzaETH race_stack `stack_master/config/NUC2/NUC2_pacejka.yaml`, identified
on their NUC2 car (m 3.54 kg, lf 0.162 m, lr 0.145 m, mu 1 in that file): front B 4.7985, C 2.1640, D 0.6502,
E 0.3732; rear B 20.0, C 1.5, D 0.6184, E 0 (1e-16). The rear B and C equal values that recur in ForzaETH's
other fits (SIM, NUC1: 20, 1.5) and look like the bounds of their fit rather than measurements; the peak lateral
force is mu D F_z, about 0.68 g front and 0.65 g rear with the default mu. They are one car's tyres on one floor,
not the f1tenth_gym car's (whose tyres were only identified as the linear C_Sf, C_Sr).

The env's interface is BicycleModel's (envs/vehicle.py): `step(steer_des, speed_des)` per substep with the same
first-order actuators (steering velocity (steer_des - steer) / dt within the rate; acceleration the same speed
loop, then CommonRoad's constraints inside the rates), `reset`, and the rear-axle pose `x, y, theta` (docs/design.md
§4): x = x_cg - lr cos(psi), y = y_cg - lr sin(psi), theta = psi. The rear-axle pose is what the env reads and
writes (a collision puts the car back with `model.x, model.y, model.theta = ...`); the centre of gravity is
derived from it at every step, so both stay consistent. RK4 at dt with the inputs held; where the tyre terms make
the ODE stiff for RK4 at dt (low speed: their rates grow as 1/v), the step is split into equal RK4 substeps (one
at the env's speeds, see `_splits`). Plain Python floats, like BicycleModel (numpy per call costs more).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from pwl.core.interfaces import VehicleParams

GRAVITY = 9.81  # CommonRoad's g
KINEMATIC_BELOW = 0.1  # |v| (m/s) under which CommonRoad's ST switches to its kinematic model
RK4_LIMIT = 2.0  # largest |lambda| dt per RK4 step (RK4 is stable to 2.78 on the negative real axis)


@dataclass(frozen=True)
class Pacejka:
    """Magic formula coefficients of one axle: F_y / (mu F_z) = D sin(C atan(B a - E (B a - atan(B a))))."""

    B: float
    C: float
    D: float
    E: float


@dataclass(frozen=True)
class SingleTrackParams:
    """The single-track model's own parameters (the car's geometry and limits are `VehicleParams`)."""

    mu: float = 1.0489  # friction coefficient
    C_Sf: float = 4.718  # front cornering stiffness per unit load (1/rad)
    C_Sr: float = 5.4562  # rear cornering stiffness per unit load (1/rad)
    h: float = 0.074  # centre of gravity height (m)
    m: float = 3.74  # mass (kg)
    I_z: float = 0.04712  # yaw inertia (kg m^2)
    v_switch: float = 7.319  # speed above which the positive acceleration limit falls as 1/v (m/s)
    tyre: str = "linear"  # linear | pacejka
    front: Pacejka = Pacejka(4.7985, 2.1640, 0.6502, 0.3732)
    rear: Pacejka = Pacejka(20.0, 1.5, 0.6184, 0.0)


def steering_constraint(delta: float, sv: float, vp: VehicleParams) -> float:
    """CommonRoad's `steering_constraints`: no steering velocity past the angle limits, within +-the rate."""
    if (delta <= -vp.max_steer and sv <= 0) or (delta >= vp.max_steer and sv >= 0):
        return 0.0
    if sv <= -vp.max_steer_rate:
        return -vp.max_steer_rate
    if sv >= vp.max_steer_rate:
        return vp.max_steer_rate
    return sv


def accel_constraint(v: float, a: float, vp: VehicleParams, sp: SingleTrackParams) -> float:
    """CommonRoad's `acceleration_constraints` (f1tenth_gym's `accl_constraints`)."""
    pos_limit = vp.max_accel * sp.v_switch / v if v > sp.v_switch else vp.max_accel
    if (v <= vp.v_min and a <= 0) or (v >= vp.v_max and a >= 0):
        return 0.0
    if a <= -vp.max_accel:
        return -vp.max_accel
    if a >= pos_limit:
        return pos_limit
    return a


def magic_formula(alpha: float, t: Pacejka) -> float:
    """Lateral force per unit (mu x vertical load) at slip angle `alpha` (rad)."""
    ba = t.B * alpha
    return t.D * math.sin(t.C * math.atan(ba - t.E * (ba - math.atan(ba))))


def derivatives(x, u, vp: VehicleParams = VehicleParams(), sp: SingleTrackParams = SingleTrackParams()) -> list:
    """The right-hand side f(x, u) of the ST model at the centre of gravity, in CommonRoad's state order
    [x, y, delta, v, psi, r, beta] and inputs [steering velocity, acceleration] (the reference the fast step
    in `SingleTrackModel.step` is tested against)."""
    g, lf, lr = GRAVITY, vp.lf, vp.lr
    lwb = lf + lr
    sv = steering_constraint(x[2], u[0], vp)
    a = accel_constraint(x[3], u[1], vp, sp)
    delta, v, psi, r, beta = x[2], x[3], x[4], x[5], x[6]
    if abs(v) < KINEMATIC_BELOW:  # CommonRoad: vehicle_dynamics_ks_cog, then beta and r from it
        beta_ks = math.atan(math.tan(delta) * lr / lwb)
        d_beta = (lr * sv) / (lwb * math.cos(delta) ** 2 * (1 + (math.tan(delta) ** 2 * lr / lwb) ** 2))
        dd_psi = 1 / lwb * (a * math.cos(beta) * math.tan(delta) - v * math.sin(beta) * d_beta * math.tan(delta)
                            + v * math.cos(beta) * sv / math.cos(delta) ** 2)
        return [v * math.cos(beta_ks + psi), v * math.sin(beta_ks + psi), sv, a,
                v * math.cos(beta_ks) * math.tan(delta) / lwb, dd_psi, d_beta]
    load_f = (g * lr - a * sp.h) / lwb  # vertical load per unit mass, front and rear axle
    load_r = (g * lf + a * sp.h) / lwb
    alpha_f = delta - beta - lf * r / v
    alpha_r = -beta + lr * r / v
    if sp.tyre == "pacejka":
        f_f = sp.mu * load_f * magic_formula(alpha_f, sp.front)
        f_r = sp.mu * load_r * magic_formula(alpha_r, sp.rear)
    else:
        f_f = sp.mu * sp.C_Sf * load_f * alpha_f
        f_r = sp.mu * sp.C_Sr * load_r * alpha_r
    return [v * math.cos(beta + psi), v * math.sin(beta + psi), sv, a, r,
            sp.m / sp.I_z * (lf * f_f - lr * f_r), (f_f + f_r) / v - r]


class SingleTrackModel:
    """CommonRoad's ST model behind BicycleModel's interface (see the module docstring).

    Attributes the env reads: the rear-axle pose `x, y, theta`, the speed `v` (of the centre of gravity),
    the wheel angle `steer`, `yaw_rate`, `slip_angle` (beta, rad), and since the reset `max_lat_accel`
    (the largest |v x yaw rate| after a substep, m/s^2) and `max_slip_angle` (the largest |beta|, rad).
    """

    def __init__(self, params: VehicleParams = VehicleParams(), dt: float = 0.01, speed_gain: float = 20.0,
                 single_track: SingleTrackParams = SingleTrackParams()):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if single_track.tyre not in ("linear", "pacejka"):
            raise ValueError(f"tyre must be linear or pacejka, got {single_track.tyre!r}")
        self.p, self.sp = params, single_track
        self.dt = float(dt)
        self.speed_gain = float(speed_gain)
        p, sp = params, single_track
        L = p.lf + p.lr
        self._pacejka = sp.tyre == "pacejka"
        # front / rear lateral force per unit mass and per unit slip angle: k0 + k1 * a (a: the acceleration)
        cf = sp.front.B * sp.front.C * sp.front.D if self._pacejka else sp.C_Sf  # slope at alpha = 0
        cr = sp.rear.B * sp.rear.C * sp.rear.D if self._pacejka else sp.C_Sr
        self._kf0, self._kf1 = sp.mu * cf * GRAVITY * p.lr / L, -sp.mu * cf * sp.h / L
        self._kr0, self._kr1 = sp.mu * cr * GRAVITY * p.lf / L, sp.mu * cr * sp.h / L
        self._mf0, self._mf1 = sp.mu * GRAVITY * p.lr / L, -sp.mu * sp.h / L  # mu x load per unit mass (pacejka)
        self._mr0, self._mr1 = sp.mu * GRAVITY * p.lf / L, sp.mu * sp.h / L
        self._m_I = sp.m / sp.I_z
        self._fast = self._stiff_free_speed()
        self._linear = not self._pacejka
        # below it no acceleration constraint acts (v_switch, v_max): the fast path of `step`
        self._v_top = min(sp.v_switch, p.v_max * (1.0 - 1e-12))
        self._coef = self._coefficients(0.0)
        self.reset(0.0, 0.0, 0.0)

    def reset(self, x: float, y: float, theta: float, v: float = 0.0, steer: float = 0.0) -> None:
        """The rear-axle pose, speed and wheel angle; yaw rate and slip angle those of the kinematic model
        (steady cornering at zero slip), so a start at speed does not begin with a transient."""
        self.x, self.y, self.theta, self.v, self.steer = float(x), float(y), float(theta), float(v), float(steer)
        L = self.p.lf + self.p.lr
        self.slip_angle = math.atan(math.tan(self.steer) * self.p.lr / L)
        self.yaw_rate = self.v * math.cos(self.slip_angle) * math.tan(self.steer) / L
        self.max_lat_accel = 0.0
        self.max_slip_angle = abs(self.slip_angle)
        self._pose = None  # (x, y, theta, x_cg, y_cg) after the last step: the CG without recomputing it

    @property
    def state(self) -> tuple[float, float, float, float]:
        """(x, y, v, theta) of the rear axle, as BicycleModel's."""
        return (self.x, self.y, self.v, self.theta)

    @property
    def cg(self) -> tuple[float, float]:
        """The centre of gravity (x_cg, y_cg): lr ahead of the rear axle along the heading."""
        lr = self.p.lr
        return (self.x + lr * math.cos(self.theta), self.y + lr * math.sin(self.theta))

    def _stiff_free_speed(self) -> float:
        """A speed above which one RK4 step of dt is stable for any acceleration (see `_splits`)."""
        v = 0.5
        while self._splits(v) > 1 and v < 1e4:
            v *= 1.25
        return v

    def _splits(self, v: float) -> int:
        """RK4 substeps for a step at speed `v`: the largest |eigenvalue| of the (r, beta) Jacobian of the
        dynamic rates (tyre slopes at zero slip, either sign of full load transfer) times the substep
        <= RK4_LIMIT."""
        p, dt = self.p, self.dt
        v = abs(v) - p.max_accel * dt  # the slowest speed within the step
        if v < KINEMATIC_BELOW:
            v = KINEMATIC_BELOW
        worst = 0.0
        for a in (p.max_accel, -p.max_accel):
            _, _, c1, c2, _, c4, c5 = self._coefficients(a)
            a11, a12, a21, a22 = -c1 / v, -c2, c4 / (v * v) - 1.0, -c5 / v
            half_tr, det = 0.5 * (a11 + a22), a11 * a22 - a12 * a21
            worst = max(worst, abs(half_tr) + math.sqrt(abs(half_tr * half_tr - det)))
        return max(1, math.ceil(worst * dt / RK4_LIMIT))

    def step(self, steer_des: float, speed_des: float) -> None:
        """Advance one substep `dt` towards the desired steering angle and speed."""
        p, dt = self.p, self.dt
        slim = p.max_steer
        steer_des = -slim if -slim > steer_des else steer_des
        steer_des = slim if slim < steer_des else steer_des
        rate = p.max_steer_rate
        d = self.steer
        sv = (steer_des - d) / dt
        sv = -rate if -rate > sv else sv
        sv = rate if rate < sv else sv
        v_min, v_max = p.v_min, p.v_max
        speed_des = v_min if v_min > speed_des else speed_des
        speed_des = v_max if v_max < speed_des else speed_des
        v = self.v
        lim = p.max_accel
        accel = self.speed_gain * (speed_des - v)
        accel = -lim if -lim > accel else accel
        accel = lim if lim < accel else accel
        if abs(accel * dt) > abs(speed_des - v):  # as BicycleModel: do not overshoot within one substep
            accel = (speed_des - v) / dt

        pose = self._pose
        x, y, th = self.x, self.y, self.theta
        if pose is not None and pose[0] == x and pose[1] == y and pose[2] == th:
            xc, yc = pose[3], pose[4]
        else:  # reset, or the env moved the car (a contact): the CG from the rear-axle pose
            lr = p.lr
            xc, yc = x + lr * math.cos(th), y + lr * math.sin(th)
        psi, r, b = th, self.yaw_rate, self.slip_angle
        cos, sin = math.cos, math.sin
        v_end, d_end = v + accel * dt, d + sv * dt
        if v < v_end:
            lo, hi = v, v_end
        else:
            lo, hi = v_end, v
        if self._linear and lo >= self._fast and hi <= self._v_top \
                and (sv == 0.0 or (-slim < d < slim and -slim < d_end < slim)):
            # The common case written out: linear tyres, one RK4 step, no constraint active (the accel and
            # steering velocity are the same at every stage, so are the loads), as `_rates` would give:
            # r' = c3 d - c2 beta - c1 r / v,  beta' = (kf d - c5 beta) / v + (c4 / v^2 - 1) r.
            coef = self._coef
            if coef[0] != accel:  # the coefficients at this acceleration (mostly the last step's)
                coef = self._coef = self._coefficients(accel)
            _, kf, c1, c2, c3, c4, c5 = coef
            hh = 0.5 * dt
            vb, dm = v + hh * accel, d + hh * sv
            i1, i2, i4 = 1.0 / v, 1.0 / vb, 1.0 / v_end
            q1, q2, q4 = c4 * i1 * i1 - 1.0, c4 * i2 * i2 - 1.0, c4 * i4 * i4 - 1.0
            r1 = c3 * d - c2 * b - c1 * i1 * r
            b1 = (kf * d - c5 * b) * i1 + q1 * r
            x1, y1 = v * cos(psi + b), v * sin(psi + b)
            # stages 2 and 3 (the midpoint, from the previous stage's slopes), summed with RK4's weights
            # in RK4's order: sx = x1 + 2 x2 + 2 x3, and so on
            rk, bk, pk = r1, b1, r  # the previous stage's yaw acceleration, slip rate and yaw rate
            sx, sy, sp, sr, sb = x1, y1, r, r1, b1
            for _ in range(2):
                rs, bs = r + hh * rk, b + hh * bk
                a = psi + hh * pk + bs
                rk = c3 * dm - c2 * bs - c1 * i2 * rs
                bk = (kf * dm - c5 * bs) * i2 + q2 * rs
                pk = rs
                sx += 2.0 * (vb * cos(a))
                sy += 2.0 * (vb * sin(a))
                sp += 2.0 * pk
                sr += 2.0 * rk
                sb += 2.0 * bk
            rs, bs = r + dt * rk, b + dt * bk  # stage 4
            a4 = psi + dt * pk + bs
            r4 = c3 * d_end - c2 * bs - c1 * i4 * rs
            b4 = (kf * d_end - c5 * bs) * i4 + q4 * rs
            w = dt / 6.0
            xc += w * (sx + v_end * cos(a4))
            yc += w * (sy + v_end * sin(a4))
            d += w * (6.0 * sv)
            v += w * (6.0 * accel)
            psi += w * (sp + rs)
            r += w * (sr + r4)
            b += w * (sb + b4)
        else:
            n = 1 if lo >= self._fast or -hi >= self._fast else self._splits(v)
            h = dt / n
            rates = self._rates
            for _ in range(n):
                # RK4 on [x, y, delta, v, psi, r, beta]; _rates gives (delta', v', psi', r', beta', course - psi)
                d1, v1, p1, r1, b1, c1 = rates(d, v, r, b, sv, accel)
                x1, y1 = v * cos(psi + c1), v * sin(psi + c1)
                hh = 0.5 * h
                va, psia = v + hh * v1, psi + hh * p1
                d2, v2, p2, r2, b2, c2 = rates(d + hh * d1, va, r + hh * r1, b + hh * b1, sv, accel)
                x2, y2 = va * cos(psia + c2), va * sin(psia + c2)
                vb, psib = v + hh * v2, psi + hh * p2
                d3, v3, p3, r3, b3, c3 = rates(d + hh * d2, vb, r + hh * r2, b + hh * b2, sv, accel)
                x3, y3 = vb * cos(psib + c3), vb * sin(psib + c3)
                vc, psic = v + h * v3, psi + h * p3
                d4, v4, p4, r4, b4, c4 = rates(d + h * d3, vc, r + h * r3, b + h * b3, sv, accel)
                x4, y4 = vc * cos(psic + c4), vc * sin(psic + c4)
                w = h / 6.0
                xc += w * (x1 + 2.0 * x2 + 2.0 * x3 + x4)
                yc += w * (y1 + 2.0 * y2 + 2.0 * y3 + y4)
                d += w * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
                v += w * (v1 + 2.0 * v2 + 2.0 * v3 + v4)
                psi += w * (p1 + 2.0 * p2 + 2.0 * p3 + p4)
                r += w * (r1 + 2.0 * r2 + 2.0 * r3 + r4)
                b += w * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        th = math.pi - (math.pi - psi) % (2.0 * math.pi)
        lr = p.lr
        x, y = xc - lr * cos(th), yc - lr * sin(th)
        self.x, self.y, self.theta = x, y, th
        self._pose = (x, y, th, xc, yc)
        self.steer, self.v, self.yaw_rate, self.slip_angle = d, v, r, b
        lat = v * r
        lat = -lat if lat < 0.0 else lat
        if lat > self.max_lat_accel:
            self.max_lat_accel = lat
        ab = -b if b < 0.0 else b
        if ab > self.max_slip_angle:
            self.max_slip_angle = ab

    def _coefficients(self, a: float) -> tuple:
        """(a, kf, c1, ..., c5) of the fast path of `step` at acceleration `a`: the front and rear lateral
        force per unit mass and slip angle kf, kr (with the load transfer of `a`) and their combinations."""
        lf, lr, mi = self.p.lf, self.p.lr, self._m_I
        kf, kr = self._kf0 + self._kf1 * a, self._kr0 + self._kr1 * a
        return (a, kf, mi * (lf * lf * kf + lr * lr * kr), mi * (lf * kf - lr * kr), mi * lf * kf,
                lr * kr - lf * kf, kf + kr)

    def _rates(self, d: float, v: float, r: float, b: float, sv: float, a: float) -> tuple:
        """(delta', v', psi', r', beta', course angle - psi) at a state, inputs held: `derivatives` in the
        fast form (constraints inline, the loads as precomputed affine functions of the acceleration)."""
        p = self.p
        lim = p.max_steer
        if (d <= -lim and sv <= 0.0) or (d >= lim and sv >= 0.0):
            sv = 0.0
        # sv is already within +-max_steer_rate (step clips it)
        amax = p.max_accel
        pos = amax * self.sp.v_switch / v if v > self.sp.v_switch else amax
        if (v <= p.v_min and a <= 0.0) or (v >= p.v_max and a >= 0.0):
            a = 0.0
        elif a <= -amax:
            a = -amax
        elif a >= pos:
            a = pos
        lf, lr = p.lf, p.lr
        if (v if v > 0.0 else -v) < KINEMATIC_BELOW:
            L = lf + lr
            t = math.tan(d)
            cd = math.cos(d)
            beta_ks = math.atan(t * lr / L)
            d_beta = (lr * sv) / (L * cd ** 2 * (1 + (t ** 2 * lr / L) ** 2))
            cb, sb = math.cos(b), math.sin(b)
            dd_psi = 1 / L * (a * cb * t - v * sb * d_beta * t + v * cb * sv / cd ** 2)
            return sv, a, v * math.cos(beta_ks) * t / L, dd_psi, d_beta, beta_ks
        inv = 1.0 / v
        alpha_f = d - b - lf * r * inv
        alpha_r = lr * r * inv - b
        if self._pacejka:
            sp = self.sp
            f_f = (self._mf0 + self._mf1 * a) * magic_formula(alpha_f, sp.front)
            f_r = (self._mr0 + self._mr1 * a) * magic_formula(alpha_r, sp.rear)
        else:
            f_f = (self._kf0 + self._kf1 * a) * alpha_f
            f_r = (self._kr0 + self._kr1 * a) * alpha_r
        return sv, a, r, self._m_I * (lf * f_f - lr * f_r), (f_f + f_r) * inv - r, b
