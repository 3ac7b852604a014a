"""Kinematic bicycle model of the car (paper §II-A): state [x, y, v, theta] at the rear axle.

Inputs are the desired steering angle and speed; the actuators follow them within the steering
rate, acceleration and speed limits of docs/design.md §4, and the state is integrated with RK4. Plain
Python floats on purpose: for one car this is ~10x faster than numpy (per-call overhead).
"""
from __future__ import annotations

import math

from pwl.core.interfaces import VehicleParams


class BicycleModel:
    """Kinematic single-track model with first-order actuators.

    Steering: the wheel angle moves towards the command at most `max_steer_rate`.
    Speed: acceleration `speed_gain * (v_des - v)`, clipped to +-`max_accel`.
    Both are held over one substep `dt` while RK4 integrates x, y, theta, v.
    """

    def __init__(self, params: VehicleParams = VehicleParams(), dt: float = 0.01,
                 speed_gain: float = 20.0):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.p = params
        self.dt = float(dt)
        self.speed_gain = float(speed_gain)
        self.x = self.y = self.theta = self.v = self.steer = 0.0

    def reset(self, x: float, y: float, theta: float, v: float = 0.0, steer: float = 0.0) -> None:
        self.x, self.y, self.theta, self.v, self.steer = float(x), float(y), float(theta), float(v), float(steer)

    @property
    def state(self) -> tuple[float, float, float, float]:
        """(x, y, v, theta), the paper's state s."""
        return (self.x, self.y, self.v, self.theta)

    def step(self, steer_des: float, speed_des: float) -> None:
        """Advance one substep `dt` towards the desired steering angle and speed."""
        p, dt = self.p, self.dt
        steer_des = min(max(steer_des, -p.max_steer), p.max_steer)
        max_dsteer = p.max_steer_rate * dt
        self.steer += min(max(steer_des - self.steer, -max_dsteer), max_dsteer)
        speed_des = min(max(speed_des, p.v_min), p.v_max)
        accel = min(max(self.speed_gain * (speed_des - self.v), -p.max_accel), p.max_accel)
        # Do not overshoot the speed command within one substep (keeps the loop stable at any gain).
        if abs(accel * dt) > abs(speed_des - self.v):
            accel = (speed_des - self.v) / dt
        k = math.tan(self.steer) / p.wheelbase  # path curvature, held over the substep

        x, y, th, v = self.x, self.y, self.theta, self.v
        # RK4 on (x, y, theta, v) with constant accel and curvature.
        def f(th_, v_):
            return v_ * math.cos(th_), v_ * math.sin(th_), v_ * k

        h = 0.5 * dt
        v2 = v + accel * h
        v4 = v + accel * dt
        k1 = f(th, v)
        k2 = f(th + h * k1[2], v2)
        k3 = f(th + h * k2[2], v2)
        k4 = f(th + dt * k3[2], v4)
        self.x = x + dt / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        self.y = y + dt / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        th = th + dt / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        self.theta = math.pi - (math.pi - th) % (2.0 * math.pi)
        self.v = min(max(v4, p.v_min), p.v_max)
