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
at the env's speeds, see `splits`). The step is compiled (envs/single_track_kernel.py, numba).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from pwl.core.interfaces import VehicleParams

from envs import single_track_kernel as kernel
from envs.single_track_kernel import KINEMATIC_BELOW

GRAVITY = 9.81  # CommonRoad's g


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
        self._prm = kernel.params(params, single_track, self.speed_gain, self.dt, GRAVITY)  # for kernel.step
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

    def step(self, steer_des: float, speed_des: float) -> None:
        """Advance one substep `dt` towards the desired steering angle and speed (envs/single_track_kernel.py)."""
        pose = self._pose
        x, y, th = self.x, self.y, self.theta
        if pose is not None and pose[0] == x and pose[1] == y and pose[2] == th:
            xc, yc = pose[3], pose[4]
        else:  # reset, or the env moved the car (a contact): the CG from the rear-axle pose
            lr = self.p.lr
            xc, yc = x + lr * math.cos(th), y + lr * math.sin(th)
        (x, y, th, self.v, self.steer, self.yaw_rate, self.slip_angle, xc, yc, self.max_lat_accel,
         self.max_slip_angle) = kernel.step(self._prm, x, y, th, self.v, self.steer, self.yaw_rate, self.slip_angle,
                                            xc, yc, self.max_lat_accel, self.max_slip_angle, float(steer_des),
                                            float(speed_des))
        self.x, self.y, self.theta = x, y, th
        self._pose = (x, y, th, xc, yc)
