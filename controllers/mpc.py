"""Kinematic MPC (paper eq. 8-9): track the path with a linearised, sparse QP solved by OSQP.

`model: steady_state` swaps the kinematic bicycle for the single-track car's steady cornering (understeer
and the rear axle's slip; docs/design.md §4a), for racing speed on `env.vehicle.model: single_track`.

The QP is built once with a fixed sparsity pattern; every solve only rewrites its numbers
(`update(q, l, u, Ax)`) and warm starts from the previous plan shifted by one step.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
import osqp
import scipy.sparse as sp
from pydantic import Field, field_validator, model_validator

from pwl.core.geometry import drop_repeated_points, path_heading
from pwl.core.interfaces import Controller, StrictModel
from pwl.core.registry import register

NX, NU = 4, 2  # z = [x, y, v, theta], u = [a, delta]
X, Y, V, TH = range(NX)
A_, D_ = range(NU)
# Entries of the discretised A_t / B_t that depend on the linearisation point, as (row, column);
# columns < NX are states (A), >= NX inputs (B). The rest of A_t is the identity, of B_t zero.
DYNAMIC_ENTRIES = (
    (X, V), (Y, V), (X, TH), (Y, TH), (X, NX + A_), (Y, NX + A_), (X, NX + D_), (Y, NX + D_),
    (TH, V), (V, NX + A_), (TH, NX + A_), (TH, NX + D_),
)
INF = np.inf
# rho starts near the value OSQP's adaptation settles at for this problem (0.3-0.7; its default
# 0.1 costs ~50 extra iterations cold) and still adapts: with active steering/rate bounds a
# fixed rho hits the iteration cap ~10% of the time. Termination is checked every 5 iterations.
OSQP_SETTINGS = dict(rho=0.7, check_termination=5)


def _diagonal_weights(values: list[float], size: int, name: str, positive: bool = False) -> list[float]:
    if len(values) != size:
        raise ValueError(f"{name} needs {size} diagonal entries, got {len(values)}")
    if any(not math.isfinite(w) or w < 0 or (positive and w == 0) for w in values):
        need = "> 0 (positive definite)" if positive else ">= 0 (positive semidefinite)"
        raise ValueError(f"{name} entries must be {need}, got {values}")
    return values


class MPCParams(StrictModel):
    horizon: int = Field(10, ge=1, le=200, description="prediction steps N")
    dt_mpc: float = Field(0.1, gt=0, le=10, description="prediction step [s]")
    rate_hz: float = Field(10.0, gt=0, le=1000, description="solves per second (command held in between)")
    speed: float | None = Field(None, gt=0, le=100, description="reference speed [m/s]; None = the env's speed "
                                 "(env.speed; the path's v outside an env)")
    Q: list[float] = Field([13.5, 13.5, 5.5, 13.0], description="state weights [x, y, v, theta]")
    Q_H: list[float] = Field([13.5, 13.5, 5.5, 13.0], description="terminal state weights")
    R: list[float] = Field([0.01, 1.0], description="input weights [a, delta] (from reference)")
    R_d: list[float] = Field([0.01, 10.0], description="input-rate weights [a, delta]")
    v_min: float = 0.0
    v_max: float | None = Field(None, le=100, description="speed bound [m/s]; None = the reference speed")
    max_accel: float | None = Field(None, gt=0, description="|a| bound; None = vehicle's")
    max_steer: float | None = Field(None, gt=0, description="|delta| bound; None = vehicle's")
    max_steer_rate: float | None = Field(None, gt=0, description="[rad/s]; None = vehicle's")
    max_jerk: float = Field(50.0, gt=0, description="|a_{t+1} - a_t| / dt_mpc bound [m/s^3]")
    max_iter: int = Field(200, ge=1, le=10_000_000, description="OSQP iteration cap (hitting it = fallback)")
    eps_abs: float = Field(1e-4, gt=0)
    eps_rel: float = Field(1e-4, ge=0)
    polish: bool = False
    model: Literal["kinematic", "steady_state"] = Field(
        "kinematic", description="prediction model: the kinematic bicycle, or the single-track model's steady "
        "cornering (understeer and the rear axle's slip, linear tyres; docs/design.md §4a)")
    understeer_gradient: float | None = Field(
        None, ge=-1, le=1, description="steady_state: K [rad per m/s^2], the circle's curvature tan(delta) / "
        "(L + K v^2), < 0 oversteer; None = the env's car (0 outside an env, or on the kinematic car)")
    rear_slip_gain: float | None = Field(
        None, ge=0, le=1, description="steady_state: the rear axle's slip angle per m/s^2 of lateral "
        "acceleration [rad s^2/m]; None = the env's car")

    @field_validator("Q", "Q_H")
    @classmethod
    def _state_weights(cls, v, info):
        return _diagonal_weights(v, NX, info.field_name)

    @field_validator("R")
    @classmethod
    def _input_weights(cls, v, info):
        return _diagonal_weights(v, NU, info.field_name, positive=True)

    @field_validator("R_d")
    @classmethod
    def _rate_weights(cls, v, info):
        return _diagonal_weights(v, NU, info.field_name)

    @property
    def fixed_v_max(self) -> float | None:
        """The speed bound known up front: v_max, else the fixed reference speed (None: the path's)."""
        return self.v_max if self.v_max is not None else self.speed

    @model_validator(mode="after")
    def _speed_range(self):
        v_max = self.fixed_v_max
        if v_max is not None and not v_max > self.v_min:
            raise ValueError(f"v_max ({v_max}) must be > v_min ({self.v_min})")
        return self


def linearized_dynamics(v: np.ndarray, theta: np.ndarray, accel: np.ndarray, delta: np.ndarray,
                        dt: float, wheelbase: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of the kinematic model linearised at (v, theta, a, delta).

    The state Jacobian J is nilpotent (J^3 = 0), so exp(J dt) = I + J dt + J^2 dt^2 / 2 and
    Gamma = int_0^dt exp(J s) ds = dt I + J dt^2 / 2 + J^2 dt^3 / 6 hold exactly: no Euler error,
    which at 2 m/s in a 1.25 m turn would misplace each 0.1 s prediction step by ~1.5 cm.
    Vectorised over the N linearisation points (`wheelbase` a number or one per point: the steady-state
    model's effective wheelbase L + K v^2, held constant over each step). Returns the A/B values (N, 12) in
    DYNAMIC_ENTRIES order (the rest of A is the identity) and the step Gamma f (N, 4) the
    linearised model takes from the linearisation point itself.
    """
    # x and y entries come in pairs: a part along the heading (c, s) and one along its left
    # normal (-s, c), i.e. what speed and turning each do to the position.
    along = np.column_stack([np.cos(theta), np.sin(theta)])
    normal = along[:, ::-1] * (-1.0, 1.0)
    tan_d = np.tan(delta)
    k = tan_d / wheelbase                        # curvature = d(theta_dot)/dv
    g = v * (1.0 + tan_d * tan_d) / wheelbase    # d(theta_dot)/d(delta)
    vk = v * k                                   # yaw rate
    h, h2, h3 = dt, dt * dt / 2.0, dt ** 3 / 6.0
    vals = np.empty((len(v), len(DYNAMIC_ENTRIES)))
    vals[:, 0:2] = h * along + (h2 * vk)[:, None] * normal    # A (x, y), v
    vals[:, 2:4] = (h * v)[:, None] * normal                  # A (x, y), theta
    vals[:, 4:6] = h2 * along + (h3 * vk)[:, None] * normal   # B (x, y), a
    vals[:, 6:8] = (h2 * v * g)[:, None] * normal             # B (x, y), delta
    vals[:, 8] = h * k                                        # A theta, v
    vals[:, 9] = h                                            # B v, a
    vals[:, 10] = h2 * k                                      # B theta, a
    vals[:, 11] = h * g                                       # B theta, delta
    step = np.empty((len(v), NX))
    step[:, 0:2] = (h * v + h2 * accel)[:, None] * along + ((h2 * v + h3 * accel) * vk)[:, None] * normal
    step[:, 2] = h * accel
    step[:, 3] = h * vk + h2 * k * accel
    return vals, step


def _project(segments: list[tuple], px: float, py: float) -> float:
    """Arc length of the point of a polyline nearest (px, py); segments (x, y, dx, dy, len^2, s, len)."""
    best_d2, best_s = math.inf, 0.0
    for ax, ay, dx, dy, len2, s, length in segments:
        t = ((px - ax) * dx + (py - ay) * dy) / len2
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        ex, ey = ax + t * dx - px, ay + t * dy - py
        d2 = ex * ex + ey * ey
        if d2 < best_d2:
            best_d2, best_s = d2, s + t * length
    return best_s


@register("controller", "mpc")
class KinematicMPC(Controller):
    """min eq. 8 s.t. eq. 9 over z_0..z_N, u_0..u_{N-1}; applies delta_0 and speed v_0 + a_0 dt.

    eq. 8:  sum_{t<N} (z_t - z_ref,t)^T Q_t (z_t - z_ref,t) + (z_N - z_ref,N)^T Q_H (z_N - z_ref,N)
            + sum_t u_t^T R_t u_t + sum_t (u_{t+1} - u_t)^T R_d (u_{t+1} - u_t)
    eq. 9:  z_{t+1} = A z_t + B u_t + C (9a, the kinematic model linearised and discretised at the
            reference), z_0 = z_cur (9b), z_min <= z_t <= z_max (9c), u_min <= u_t <= u_max (9d),
            u'_min <= (u_{t+1} - u_t) / dt <= u'_max (9e); z = [x, y, v, theta], u = [a, delta].

    The linearisation point is the reference: the path resampled by arc length at the reference
    speed (as far as the car can reach it from its own speed, see `reference`), with feedforward
    inputs (the steering of its curvature, the acceleration of its speed profile). The QP's
    variables are the deviations from it, w = [dz_0..dz_N, du_0..du_{N-1}]: all of order
    centimetres, whatever the world coordinates, which keeps OSQP well scaled.
    Constraint rows, in order: initial state (4), dynamics (4N), speed on v_1..v_N (N), input
    bounds (2N), input rates within the plan (2(N-1)), steering rate against the steering
    applied last (1).
    """

    Params = MPCParams

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        p, veh = self.params, self.vehicle
        self.N = p.horizon
        steady = p.model == "steady_state"
        self.understeer = (p.understeer_gradient or 0.0) if steady else 0.0
        self.rear_slip = (p.rear_slip_gain or 0.0) if steady else 0.0
        self.max_accel = p.max_accel if p.max_accel is not None else veh.max_accel
        self.max_steer = p.max_steer if p.max_steer is not None else veh.max_steer
        rate = p.max_steer_rate if p.max_steer_rate is not None else veh.max_steer_rate
        self.max_dsteer = rate * p.dt_mpc
        self.max_daccel = p.max_jerk * p.dt_mpc
        # Speed bound: v_max, else the fixed reference speed, else the path's fastest v (set_path).
        self._v_max_fixed = p.fixed_v_max
        self.v_max = self._v_max_fixed if self._v_max_fixed is not None else 2.0
        # Integer substep schedule: float time accumulates rounding and skips/doubles solves.
        self.period = max(1, round(1.0 / (p.rate_hz * self.dt)))
        self.stats = {"mpc_solves": 0, "mpc_fallbacks": 0}
        self._build_qp()
        self.reset()

    def cruise_speed(self, reference: float) -> float:
        return min(super().cruise_speed(reference), self._v_max_fixed or math.inf)

    def reset(self) -> None:
        super().reset()
        # A fresh solver (~1 ms): OSQP's adapted rho and factorisation are history too, and an
        # episode must not depend on the ones before it.
        self._prob = osqp.OSQP()
        self._prob.setup(self._P, self._q, self._A, self._l - 1.0, self._u + 1.0, **self._settings)
        self._substep = 0
        self._command = (0.0, 0.0)
        self._ref_path: dict[str, np.ndarray] | None = None
        self.plan_z: np.ndarray | None = None   # (N+1, 4) last plan (after a fallback: shifted)
        self.plan_u: np.ndarray | None = None   # (N, 2)
        self._y: np.ndarray | None = None       # duals of the last successful solve
        self._last_ref: np.ndarray | None = None

    def wheelbase(self, v: np.ndarray | float) -> np.ndarray | float:
        """The prediction model's wheelbase at speed v: L for the kinematic model, L + K v^2 (the steady
        circle of the single-track model, curvature tan(delta) / (L + K v^2)) for `steady_state`."""
        L = self.vehicle.wheelbase  # an oversteering car (K < 0): no shorter than L / 4 past its critical speed
        return np.maximum(L + self.understeer * np.square(v), 0.25 * L)

    def course(self, z: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """The state the prediction model moves: the rear axle's heading turned by its steady slip angle
        (rear_slip x the lateral acceleration of the reference's first step, v^2 kappa), so that the
        position moves along the angle; the kinematic model's angle is the heading itself."""
        if self.rear_slip == 0.0:
            return z
        ds = float(np.hypot(*(ref[1, :2] - ref[0, :2])))
        kappa = (ref[1, TH] - ref[0, TH]) / ds if ds > 1e-6 else 0.0
        z = z.copy()
        z[TH] -= self.rear_slip * float(z[V]) ** 2 * kappa
        return z

    # ------------------------------------------------------------------ QP structure (once)

    def _build_qp(self) -> None:
        N, p = self.N, self.params
        self.n_z = NX * (N + 1)
        n = self.n_z + NU * N
        zi = lambda t, i: NX * t + i             # noqa: E731  (column of state i at step t)
        ui = lambda t, j: self.n_z + NU * t + j  # noqa: E731

        # Cost 1/2 w' P w + q' w: P = 2 blkdiag(Q, ..., Q, Q_H, R, ..., R) + the R_d differences.
        diag = 2.0 * np.concatenate([np.tile(p.Q, N), p.Q_H, np.tile(p.R, N)]).astype(float)
        rows, cols, vals = list(range(n)), list(range(n)), list(diag)
        for j in range(NU):
            for t in range(N - 1):  # (u_{t+1} - u_t)' R_d (u_{t+1} - u_t)
                a, b = ui(t, j), ui(t + 1, j)
                vals[a] += 2.0 * p.R_d[j]
                vals[b] += 2.0 * p.R_d[j]
                rows.append(a), cols.append(b), vals.append(-2.0 * p.R_d[j])
        P = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
        self._two_rd = 2.0 * np.asarray(p.R_d)

        # Constraints. Every entry is listed explicitly so none is dropped when its value is 0.
        rows, cols, vals, dyn = [], [], [], []

        def entry(r, c, v=0.0):
            rows.append(r), cols.append(c), vals.append(v)
            return len(rows) - 1

        r = 0
        for i in range(NX):                       # dz_0 = z_cur - zref_0
            entry(r + i, zi(0, i), 1.0)
        r += NX
        for t in range(N):                        # dz_{t+1} - A_t dz_t - B_t du_t = residual_t
            for i in range(NX):
                entry(r + i, zi(t + 1, i), 1.0)
                entry(r + i, zi(t, i), -1.0)
            dyn.append([entry(r + i, zi(t, c) if c < NX else ui(t, c - NX)) for i, c in DYNAMIC_ENTRIES])
            r += NX
        self._row_v = r
        for t in range(1, N + 1):                 # speed bounds
            entry(r, zi(t, V), 1.0)
            r += 1
        self._row_u = r
        for t in range(N):                        # input bounds
            for j in range(NU):
                entry(r, ui(t, j), 1.0)
                r += 1
        self._row_rate = r
        for t in range(N - 1):                    # input rate bounds
            for j in range(NU):
                entry(r, ui(t + 1, j), 1.0)
                entry(r, ui(t, j), -1.0)
                r += 1
        self._row_prev = r                        # steering rate against the applied steering
        entry(r, ui(0, D_), 1.0)
        m = r + 1

        # Tag every entry with its list index to learn where the CSC conversion puts it.
        tags = sp.csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(m, n))
        order = tags.data.astype(int) - 1         # CSC slot -> entry
        slot = np.empty_like(order)
        slot[order] = np.arange(len(order))       # entry -> CSC slot
        self._Ax = np.asarray(vals, dtype=float)[order]
        self._dyn_slots = slot[np.asarray(dyn)]   # (N, 12)
        # OSQP scales the problem once, at setup: give it typical dynamics, not zeros.
        typical, _ = linearized_dynamics(np.full(N, max(self.v_max, 0.1)), np.full(N, 0.5), np.zeros(N),
                                         np.full(N, 0.2), p.dt_mpc, self.vehicle.wheelbase)
        self._Ax[self._dyn_slots] = -typical
        A = sp.csc_matrix((self._Ax.copy(), tags.indices, tags.indptr), shape=(m, n))

        self._u_lo = np.array([-self.max_accel, -self.max_steer])
        self._rate_lo = np.array([-self.max_daccel, -self.max_dsteer])
        self._v_reach = np.arange(1, N + 1) * p.dt_mpc * self.max_accel
        self._steps = np.arange(N + 1) * p.dt_mpc
        self._ramp = self._steps * self.max_accel  # speed change reachable by each step
        # Arc length of each step from the speeds (N+1,), linear in between: s_t = trapezoid @ v.
        self._trapezoid = 0.5 * p.dt_mpc * (np.tri(N + 1, k=-1) + np.tri(N + 1))
        self._trapezoid[:, 0] -= 0.5 * p.dt_mpc
        self._q = np.zeros(n)
        self._l = np.zeros(m)
        self._u = np.zeros(m)
        self._P, self._A = sp.triu(P, format="csc"), A
        self._settings = dict(verbose=False, warm_starting=True, polishing=p.polish, max_iter=p.max_iter,
                              eps_abs=p.eps_abs, eps_rel=p.eps_rel, **OSQP_SETTINGS)
        self._y_shift = self._dual_shift(m)
        self._y_zero = np.zeros(m)

    def _dual_shift(self, m: int) -> np.ndarray:
        """Row permutation moving each block's duals one step earlier (last step kept)."""
        idx = np.arange(m)
        for start, stop, width in ((NX, self._row_v, NX), (self._row_v, self._row_u, 1),
                                   (self._row_u, self._row_rate, NU),
                                   (self._row_rate, self._row_prev, NU)):
            if stop - start > width:
                idx[start:stop - width] = np.arange(start + width, stop)
        return idx

    # ------------------------------------------------------------------ reference

    def set_path(self, path: np.ndarray) -> None:
        super().set_path(path)
        if self._v_max_fixed is None and len(self.path):
            self.v_max = max(float(np.max(self.path[:, 2])), self.params.v_min + 1e-3)
        self._ref_path = self._prepare_path(self.path) if len(self.path) else None

    def _prepare_path(self, path: np.ndarray) -> dict[str, np.ndarray]:
        """Per-path tables for `reference`: vertices [x, y, v, heading] by arc length, with a
        straight tail so a horizon longer than the remaining path extrapolates instead of
        stopping. Heading is geometric (central differences), not the path's theta column."""
        path = drop_repeated_points(path)
        xy = path[:, :2]
        heading = path_heading(xy)
        heading[1:] = heading[0] + np.cumsum((np.diff(heading) + math.pi) % (2.0 * math.pi) - math.pi)
        tail = xy[-1] + 100.0 * np.array([math.cos(heading[-1]), math.sin(heading[-1])])
        table = np.empty((len(path) + 1, NX))
        table[:-1, :2], table[-1, :2] = xy, tail
        table[:-1, V], table[-1, V] = path[:, 2], path[-1, 2]
        table[:-1, TH], table[-1, TH] = heading, heading[-1]
        np.clip(table[:, V], self.params.v_min, self.v_max, out=table[:, V])
        seg = np.diff(table[:, :2], axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        s = np.concatenate([[0.0], np.cumsum(seg_len)])
        # Time to reach each vertex at the path's speeds (floored so a stop does not divide by 0).
        v_mean = np.maximum(0.5 * (table[1:, V] + table[:-1, V]), 0.05)
        time = np.concatenate([[0.0], np.cumsum(seg_len / v_mean)])
        # Plain-float segments for the projection: ~10 segments are cheaper in a Python loop
        # than in a dozen numpy calls.
        segments = list(zip(table[:-1, X].tolist(), table[:-1, Y].tolist(), seg[:, 0].tolist(),
                            seg[:, 1].tolist(), (seg_len ** 2).tolist(), s[:-1].tolist(), seg_len.tolist()))
        return dict(segments=segments, s=s, inv_len=1.0 / seg_len, table=table,
                    delta=np.diff(table, axis=0), time=time, v=table[:, V].copy())

    def reference(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference states (N+1, 4) and inputs (N, 2), from the path point nearest the car.

        The reference speed (the fixed one, or the path's at the times it is reached) is capped
        to what the car can reach from its own speed at max_accel, starting at the car's speed;
        the points are spaced along the arc length by that speed (trapezoid per dt_mpc). A car
        slower than the reference (a standing start) thus gets a reference it can keep up with,
        not one running ahead whose points it could only approach by cutting the corner
        (docs/design.md §7). The heading is unwrapped to within pi of the car's, so a path
        crossing +-pi is no 2 pi error.
        """
        rp, p = self._ref_path, self.params
        s0 = _project(rp["segments"], float(z[X]), float(z[Y]))
        v0 = float(z[V])
        if p.speed is not None:
            v = np.maximum(v0 - self._ramp, min(max(p.speed, p.v_min), self.v_max))
        else:
            t0 = np.interp(s0, rp["s"], rp["time"])
            v = np.interp(t0 + self._steps, rp["time"], rp["v"])  # = the speed at s(t): both linear
            np.maximum(v, v0 - self._ramp, out=v)
        np.minimum(v, v0 + self._ramp, out=v)
        s = self._trapezoid @ v
        s += s0
        # Linear interpolation of all four columns at once.
        k = np.minimum(np.searchsorted(rp["s"], s, side="right") - 1, len(rp["inv_len"]) - 1)
        ref = rp["table"][k] + ((s - rp["s"][k]) * rp["inv_len"][k])[:, None] * rp["delta"][k]
        ref[:, V] = v
        ref[:, TH] += 2.0 * math.pi * round((z[TH] - ref[0, TH]) / (2.0 * math.pi))
        # Feedforward: the steering that turns the heading by d_theta over d_s, and the
        # acceleration of the reference speed profile.
        ds = np.maximum(np.diff(s), 1e-6)
        u_ref = np.empty((self.N, NU))
        u_ref[:, A_] = np.diff(ref[:, V]) / p.dt_mpc
        u_ref[:, D_] = np.arctan(self.wheelbase(ref[:-1, V]) * np.diff(ref[:, TH]) / ds)
        np.clip(u_ref, self._u_lo, -self._u_lo, out=u_ref)
        return ref, u_ref

    # ------------------------------------------------------------------ solve

    def control(self, state) -> tuple[float, float]:
        if self._substep % self.period == 0 and self._ref_path is not None:
            self._command = self._solve(np.asarray(state, dtype=float)[:NX])
        self._substep += 1
        return self._command

    def _update_qp(self, z: np.ndarray, ref: np.ndarray, u_ref: np.ndarray) -> None:
        """Write this call's numbers into the fixed-structure QP (deviation variables)."""
        N, p = self.N, self.params
        vals, step = linearized_dynamics(ref[:N, V], ref[:N, TH], u_ref[:, A_], u_ref[:, D_],
                                         p.dt_mpc, self.wheelbase(ref[:N, V]))
        self._Ax[self._dyn_slots] = -vals
        # Rate cost on u = u_ref + du: the reference's own input changes enter linearly.
        du_ref = np.diff(u_ref, axis=0)
        q_u = self._q[self.n_z:].reshape(N, NU)
        q_u[:] = 0.0
        q_u[1:] += self._two_rd * du_ref
        q_u[:-1] -= self._two_rd * du_ref

        l, u = self._l, self._u
        l[:NX] = u[:NX] = z - ref[0]
        # The reference need not follow the model: the dynamics rows carry its mismatch.
        l[NX:self._row_v] = u[NX:self._row_v] = (step - np.diff(ref, axis=0)).ravel()
        # Speed bounds widened to what full braking/acceleration reaches from the current speed,
        # so a car outside [v_min, v_max] does not make the QP infeasible.
        v_ref = ref[1:, V]
        l[self._row_v:self._row_u] = np.minimum(p.v_min, z[V] + self._v_reach) - v_ref
        u[self._row_v:self._row_u] = np.maximum(self.v_max, z[V] - self._v_reach) - v_ref
        l[self._row_u:self._row_rate] = (self._u_lo - u_ref).ravel()
        u[self._row_u:self._row_rate] = (-self._u_lo - u_ref).ravel()
        l[self._row_rate:self._row_prev] = (self._rate_lo - du_ref).ravel()
        u[self._row_rate:self._row_prev] = (-self._rate_lo - du_ref).ravel()
        if self.plan_u is None:  # nothing applied yet: no rate limit against it
            l[self._row_prev], u[self._row_prev] = -INF, INF
        else:
            applied = min(max(self.plan_u[0, D_], -self.max_steer), self.max_steer)
            l[self._row_prev] = max(applied - self.max_dsteer, -self.max_steer) - u_ref[0, D_]
            u[self._row_prev] = min(applied + self.max_dsteer, self.max_steer) - u_ref[0, D_]
        self._prob.update(q=self._q, l=l, u=u, Ax=self._Ax)

    def _shifted_plan(self, z: np.ndarray, ref: np.ndarray, u_ref: np.ndarray):
        """The previous plan one step later (the reference if there is none), starting at z.

        The new last step repeats the last deviation from the reference (not the last absolute
        state, which is one step behind the new horizon's end).
        """
        if self.plan_z is None:
            plan_z, plan_u = ref.copy(), u_ref.copy()
        else:
            plan_z = np.vstack([self.plan_z[1:], ref[-1:] + self.plan_z[-1:] - self._last_ref[-1:]])
            plan_u = np.vstack([self.plan_u[1:], self.plan_u[-1:]])
        plan_z[0] = z
        return plan_z, plan_u

    def _solve(self, z: np.ndarray) -> tuple[float, float]:
        ref, u_ref = self.reference(z)
        z = self.course(z, ref)
        self._update_qp(z, ref, u_ref)
        shifted_z, shifted_u = self._shifted_plan(z, ref, u_ref)
        self._prob.warm_start(x=np.concatenate([(shifted_z - ref).ravel(), (shifted_u - u_ref).ravel()]),
                              y=self._y_zero if self._y is None else self._y[self._y_shift])
        result = self._prob.solve(raise_error=False)
        self.stats["mpc_solves"] += 1
        w = result.x
        if result.info.status_val == osqp.SolverStatus.OSQP_SOLVED and np.all(np.isfinite(w)):
            self.plan_z = ref + w[:self.n_z].reshape(self.N + 1, NX)
            self.plan_u = u_ref + w[self.n_z:].reshape(self.N, NU)
            self._y = result.y.copy()
        else:  # keep driving the last good plan rather than a half-converged one
            self.stats["mpc_fallbacks"] += 1
            self.plan_z, self.plan_u = shifted_z, shifted_u
            self._y = None
        self.debug["predicted_path"] = self.plan_z[:, :2].copy()
        self._last_ref = ref
        self.debug["reference_path"] = ref[:, :2]
        a0, steer = float(self.plan_u[0, A_]), float(self.plan_u[0, D_])
        steer = min(max(steer, -self.max_steer), self.max_steer)
        speed = min(max(float(z[V]) + a0 * self.params.dt_mpc, self.params.v_min), self.v_max)
        return steer, speed
