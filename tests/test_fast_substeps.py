"""The compiled substeps (envs/fast_substeps.py) against the Python classes they replace: bit for bit."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.pure_pursuit import PurePursuit
from envs.fast_substeps import COLUMNS, ST_COLUMNS, PurePursuitSubsteps, SingleTrackSubsteps
from envs.path_env import PathPlanningEnv
from envs.single_track import Pacejka, SingleTrackModel, SingleTrackParams
from envs.vehicle import BicycleModel
from pwl.core.interfaces import VehicleParams


def random_path(rng: np.random.Generator, n: int = 10) -> np.ndarray:
    """A wiggly path (n, 4) ahead of the origin, speeds 0.5-6 m/s."""
    s = np.cumsum(rng.uniform(0.05, 0.6, n))
    heading = np.cumsum(rng.normal(0.0, 0.3, n))
    x, y = np.cumsum(np.cos(heading) * np.diff(s, prepend=0.0)), np.cumsum(np.sin(heading) * np.diff(s, prepend=0.0))
    return np.column_stack([x + rng.normal(0, 0.3), y + rng.normal(0, 0.3), rng.uniform(0.5, 6.0, n), heading])


@pytest.mark.parametrize("lookahead, speed", [(0.8, None), (0.3, 2.5), ({"min": 0.4, "max": 2.0, "gain": 0.35}, None)])
def test_rows_are_the_python_controller_and_model_bit_for_bit(lookahead, speed):
    rng = np.random.default_rng(7)
    vehicle = VehicleParams()
    for trial in range(300):
        dt = float(rng.choice([0.01, 0.02, 0.05]))
        ctrl, model = PurePursuit(vehicle, dt, lookahead=lookahead, speed=speed), BicycleModel(vehicle, dt)
        model.reset(*rng.normal(0.0, 0.5, 2), rng.normal(0.0, 0.6), v=rng.uniform(0.0, 7.0), steer=rng.uniform(-0.4, 0.4))
        model.max_lat_accel = rng.uniform(0.0, 3.0)
        path = random_path(rng, int(rng.integers(2, 14)))
        ctrl.set_path(path)
        n = int(rng.integers(1, 25))
        rows = PurePursuitSubsteps(ctrl, model, n).run(ctrl.path, model)
        assert rows is not None
        for k in range(n):
            model.step(*ctrl.control(model.state))
            want = (model.x, model.y, model.theta, model.v, model.steer, model.max_lat_accel,
                    *ctrl.debug["lookahead_point"])
            assert tuple(rows[k]) == want, (trial, k, dict(zip(COLUMNS, rows[k])), want)


@pytest.mark.parametrize("tyre", ["linear", "pacejka"])
def test_single_track_rows_are_the_python_model_bit_for_bit(tyre):
    """From rest (CommonRoad's kinematic blend below 0.1 m/s) to beyond v_switch, on both tyre models, with the
    rear-axle pose moved between calls (the env's contact) or not (the cached centre of gravity)."""
    rng = np.random.default_rng(11)
    vehicle = VehicleParams()
    for trial in range(200):
        sp = SingleTrackParams(tyre=tyre, mu=float(rng.uniform(0.5, 1.2)),
                               front=Pacejka(4.8, 2.16, 0.65, float(rng.uniform(0.0, 0.4))))
        dt = float(rng.choice([0.01, 0.02]))
        ctrl = PurePursuit(vehicle, dt, lookahead={"min": 0.4, "max": 2.5, "gain": 0.3})
        model = SingleTrackModel(vehicle, dt, single_track=sp)
        model.reset(*rng.normal(0.0, 0.5, 2), rng.normal(0.0, 0.6), v=float(rng.choice([0.0, 0.05, 2.0, 6.0, 8.5])),
                    steer=rng.uniform(-0.4, 0.4))
        if trial % 2:
            model.step(0.1, 3.0)  # the CG cached from a step
        path = random_path(rng, int(rng.integers(2, 14)))
        path[:, 2] *= float(rng.choice([0.2, 1.0, 2.0]))
        ctrl.set_path(path)
        n = int(rng.integers(1, 25))
        rows = SingleTrackSubsteps(ctrl, model, n).run(ctrl.path, model)
        assert rows is not None
        for k in range(n):
            model.step(*ctrl.control(model.state))
            want = (model.x, model.y, model.theta, model.v, model.steer, model.max_lat_accel,
                    *ctrl.debug["lookahead_point"], model.yaw_rate, model.slip_angle, model.max_slip_angle,
                    *model._pose[3:])
            assert tuple(rows[k]) == want, (trial, k, dict(zip(ST_COLUMNS, rows[k])), want)


def test_a_path_with_a_repeated_point_is_left_to_python():
    ctrl, model = PurePursuit(VehicleParams()), BicycleModel(VehicleParams())
    path = np.array([[0.0, 0.0, 2.0, 0.0], [1.0, 0.0, 2.0, 0.0], [1.0, 0.0, 2.0, 0.0], [2.0, 0.0, 2.0, 0.0]])
    assert PurePursuitSubsteps(ctrl, model, 3).run(path, model) is None
    assert PurePursuitSubsteps(ctrl, model, 3).run(path[:1], model) is None
    path[1, 0] = math.nan
    assert PurePursuitSubsteps(ctrl, model, 3).run(path, model) is None


def episodes(monkeypatch, jit: str, config: dict, n: int = 4, agent=None) -> list:
    """Everything an episode gives (observations, rewards, the car's state, the stats), step by step."""
    monkeypatch.setenv("PWL_JIT", jit)
    env = PathPlanningEnv(config)
    assert (env._compiled is not None) == (jit == "1")
    rng, out = np.random.default_rng(1), []
    for e in range(n):
        obs, _ = env.reset(seed=e)
        done = False
        while not done:
            action = agent(obs) if agent is not None else rng.uniform(-0.4, 0.4, env.action_space.shape)
            obs, reward, term, trunc, info = env.step(action)
            m = env.model
            out.append((obs.tobytes(), reward, m.x, m.y, m.theta, m.v, m.steer, m.max_lat_accel,
                        env._stats["min_clearance"], env.controller.debug["lookahead_point"]))
            done = term or trunc
        out.append(sorted(info["episode_stats"].items()))
    return out


@pytest.mark.parametrize("config", [
    {"obstacles": {"layout": "random", "count": [2, 4]}, "env": {"predict_time": 2.0}},  # crashes into boxes
    {"env": {"speed": 3.0, "time_limit_s": 6.0}},  # walls
    {"controller": {"lookahead": {"min": 0.5, "max": 2.0, "gain": 0.4}}, "env": {"speed": None, "time_limit_s": 5.0}},
    # the other cars and moving boxes move between the compiled rows' queries, as between the Python substeps
    {"opponents": {"count": 2, "gap_m": [1.5, 4.0], "speed": {"ratio": [0.4, 0.7]}}, "env": {"time_limit_s": 6.0}},
    {"obstacles": {"layout": "random", "count": 3, "motion": {"kind": "across", "speed": [0.3, 0.6]}},
     "env": {"time_limit_s": 6.0}},
    # the single-track model: at the raceline's speed, Pacejka tyres, and mass and friction drawn per episode
    {"env": {"vehicle": {"model": "single_track"}, "speed": None, "speed_scale": 0.8, "time_limit_s": 5.0}},
    {"env": {"vehicle": {"model": "single_track", "tyre": "pacejka"}, "speed": 4.0, "time_limit_s": 5.0}},
    {"obstacles": {"layout": "random", "count": [2, 4]},
     "env": {"vehicle": {"model": "single_track"}, "randomize": {"vehicle.mu": [0.6, 1.0], "vehicle.m": [3.0, 4.5]}}},
])
def test_the_env_gives_the_same_episodes_with_and_without_the_compiled_substeps(monkeypatch, config):
    assert episodes(monkeypatch, "1", config) == episodes(monkeypatch, "0", config)


def test_clean_laps_past_boxes_are_the_same_too(monkeypatch):
    """Zero offsets on the 2obs layout with a small offset to pass the boxes: whole laps with clearances."""
    config = {"obstacles": {"layout": "2obs"}, "env": {"predict_time": 2.0, "time_limit_s": 8.0}}
    a = episodes(monkeypatch, "1", config, n=2, agent=lambda obs: np.full(10, 0.25))
    assert a == episodes(monkeypatch, "0", config, n=2, agent=lambda obs: np.full(10, 0.25))
    assert any(math.isfinite(step[8]) for step in a if isinstance(step, tuple))  # the box clearance was taken


def test_other_cases_take_the_python_substeps(monkeypatch):
    monkeypatch.setenv("PWL_JIT", "1")
    assert PathPlanningEnv({"controller": {"name": "stanley"}})._compiled is None
    env = PathPlanningEnv({"env": {"control_delay_s": 0.02}})  # a delay: compiled rows, but never used
    env.reset(seed=0)
    env.step(np.zeros(10))
    assert env._compiled is not None and env._realism.actuates
