"""The MPC's steady-state prediction model (controllers/mpc.py `model: steady_state`): the car constants it takes
from the env's car against the single-track model's own steady circles, and what they buy at speed."""
from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest

from controllers.mpc import KinematicMPC
from envs.config import VehicleConfig
from envs.path_env import PathPlanningEnv
from envs.single_track import SingleTrackModel
from pwl.core.interfaces import VehicleParams

VP = VehicleParams()
L = VP.wheelbase


def steady_circle(vc: VehicleConfig, speed: float, steer: float) -> tuple[float, float]:
    """(curvature of the rear axle's path, the rear axle's slip angle heading - course) after the single-track
    car has held `steer` and `speed` for 30 s, measured from its rear-axle positions."""
    car = SingleTrackModel(VP, 0.01, single_track=vc.single_track())
    car.reset(0.0, 0.0, 0.0, v=speed, steer=steer)
    for _ in range(3000):
        car.step(steer, speed)
    xs, ths = [], []
    for _ in range(3):
        xs.append((car.x, car.y))
        ths.append(car.theta)
        car.step(steer, speed)
    (x0, y0), (x1, y1), (x2, y2) = xs
    course = math.atan2(y2 - y0, x2 - x0)
    turn = (math.atan2(y2 - y1, x2 - x1) - math.atan2(y1 - y0, x1 - x0))
    return turn / math.hypot(x2 - x1, y2 - y1), ths[1] - course


@pytest.mark.parametrize("tyre, speed, steer", [("linear", 3.0, 0.1), ("linear", 6.0, 0.05), ("linear", 5.0, -0.08),
                                                ("pacejka", 3.0, 0.04), ("pacejka", 5.0, -0.015)])
def test_the_constants_are_the_single_track_cars_steady_circle(tyre, speed, steer):
    """curvature tan(delta) / (L + K v^2) and rear slip = rear_slip_gain x v^2 kappa, from the tyres' stiffness
    (Pacejka: in its linear range, about 1 m/s^2), against the simulated car."""
    vc = VehicleConfig(model="single_track", tyre=tyre)
    c = vc.steady_cornering()
    kappa, slip = steady_circle(vc, speed, steer)
    assert kappa == pytest.approx(math.tan(steer) / (L + c["understeer_gradient"] * speed ** 2), rel=0.02)
    assert slip == pytest.approx(c["rear_slip_gain"] * speed ** 2 * kappa, rel=0.03)
    assert c["understeer_gradient"] > 0 and abs(slip) > 0.003  # F1TENTH's car understeers and its rear slips


def test_the_kinematic_car_has_no_slip_and_the_model_is_then_the_kinematic_mpc():
    assert VehicleConfig().steady_cornering() == {"understeer_gradient": 0.0, "rear_slip_gain": 0.0}
    path = circle(4.0, 2.0)
    runs = []
    for params in ({}, {"model": "steady_state", "understeer_gradient": 0.0, "rear_slip_gain": 0.0}):
        mpc, car = KinematicMPC(speed=2.0, **params), SingleTrackModel(VP, 0.01)
        car.reset(0.0, 0.1, 0.05, v=1.5)
        runs.append(track(mpc, car, path, 300))
    assert np.array_equal(runs[0][0], runs[1][0])


def circle(radius: float, speed: float, turns: float = 2.0) -> np.ndarray:
    """A left circle through the origin tangent to +x (centre (0, R)), as path rows [x, y, v, theta]."""
    phi = np.arange(0.0, turns * 2.0 * math.pi, 0.01 / radius)
    return np.column_stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi)), np.full(len(phi), speed), phi])


def track(mpc: KinematicMPC, car, path: np.ndarray, substeps: int, radius: float = 4.0):
    """Drive `car` with `mpc` along the part of `path` ahead of it (re-planned every 10 substeps); returns the
    commands and the rear axle's distance from the circle after each substep."""
    commands, errors = [], []
    for k in range(substeps):
        if k % 10 == 0:
            i = int(np.argmin(np.hypot(path[:, 0] - car.x, path[:, 1] - car.y)))
            mpc.set_path(path[i:i + 1500])
        command = mpc.control(car.state)
        car.step(*command)
        commands.append(command)
        errors.append(math.hypot(car.x, car.y - radius) - radius)
    return np.array(commands), np.array(errors)


@pytest.mark.parametrize("tyre, radius, speed", [("linear", 4.0, 6.0), ("linear", 3.0, 4.0), ("pacejka", 5.0, 5.0)])
def test_at_speed_the_steady_state_model_tracks_where_the_kinematic_one_drifts_wide(tyre, radius, speed):
    """A circle at 5-9 m/s^2 on the single-track car: the kinematic prediction settles 15-30 cm outside (the
    understeer and the rear axle's slip it does not know), the steady-state one within 6 cm, 5x closer."""
    vc = VehicleConfig(model="single_track", tyre=tyre)
    path = circle(radius, speed)
    offsets = {}
    for model in ("kinematic", "steady_state"):
        mpc = KinematicMPC(speed=speed, model=model, **vc.steady_cornering())
        car = SingleTrackModel(VP, 0.01, single_track=vc.single_track())
        car.reset(0.0, 0.0, 0.0, v=speed)
        _, errors = track(mpc, car, path, 600, radius)
        offsets[model] = float(np.mean(np.abs(errors[300:])))
        assert mpc.stats["mpc_fallbacks"] == 0
    assert offsets["kinematic"] > 0.12
    assert offsets["steady_state"] < 0.06
    assert offsets["steady_state"] < offsets["kinematic"] / 4


def test_the_env_gives_the_mpc_its_cars_constants_unless_set():
    vehicle = {"model": "single_track", "tyre": "pacejka"}
    expect = VehicleConfig(**vehicle).steady_cornering()
    env = PathPlanningEnv({"env": {"vehicle": vehicle}, "controller": {"name": "mpc", "model": "steady_state"}})
    assert (env.controller.understeer, env.controller.rear_slip) == (expect["understeer_gradient"],
                                                                     expect["rear_slip_gain"])
    env = PathPlanningEnv({"env": {"vehicle": vehicle},
                           "controller": {"name": "mpc", "model": "steady_state", "understeer_gradient": 0.001}})
    assert env.controller.understeer == 0.001
    env = PathPlanningEnv({"env": {"vehicle": vehicle}, "controller": {"name": "mpc"}})  # kinematic: no constants
    assert (env.controller.understeer, env.controller.rear_slip) == (0.0, 0.0)


@pytest.mark.parametrize("bad", [{"model": "dynamic"}, {"rear_slip_gain": -0.1}, {"understeer_gradient": 2.0},
                                 {"understeer_gradient": True}])
def test_bad_prediction_parameters_are_refused(bad):
    with pytest.raises(pydantic.ValidationError):
        KinematicMPC(**bad)
