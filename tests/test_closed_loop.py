"""The lattice's closed-loop check (agents/closed_loop.py): the rectangle clearance against hand-worked
cases, the rollout against the env's own car, and the check against the collisions it is for."""
from __future__ import annotations

import math

import numpy as np
import pytest

from agents.closed_loop import ClosedLoop, rectangle_clearance
from agents.lattice import LatticeAgent
from envs.path_env import PathPlanningEnv
from pwl.core.interfaces import VehicleParams

REAR, FRONT, HW = 0.1249, 0.4551, 0.155


@pytest.mark.parametrize("point, expect", [
    ((FRONT + 0.3, 0.0), 0.3),                      # ahead of the front
    ((-REAR - 0.2, 0.05), 0.2),                     # behind the rear
    ((0.2, HW + 0.1), 0.1),                         # beside
    ((FRONT + 0.3, HW + 0.4), 0.5),                 # off the front-left corner: 3-4-5
    ((0.2, 0.0), -min(0.2 + REAR, FRONT - 0.2, HW)),  # inside: minus the depth to the nearest edge
])
def test_rectangle_clearance_by_hand(point, expect):
    assert rectangle_clearance(np.zeros((1, 3)), np.array([point]), REAR, FRONT, HW) == pytest.approx(expect)


def test_rectangle_clearance_turns_with_the_pose():
    # the car at (1, 2) heading +90 deg: its front points along +y
    pose = np.array([[1.0, 2.0, math.pi / 2]])
    assert rectangle_clearance(pose, np.array([[1.0, 2.0 + FRONT + 0.25]]), REAR, FRONT, HW) == pytest.approx(0.25)
    assert rectangle_clearance(pose, np.array([[1.0 - HW - 0.07, 2.1]]), REAR, FRONT, HW) == pytest.approx(0.07)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, math.pi / 2]])  # the smallest over poses and points
    pts = np.array([[5.0, 5.0], [1.0, 2.0 + FRONT + 0.25]])
    assert rectangle_clearance(poses, pts, REAR, FRONT, HW) == pytest.approx(0.25)
    assert rectangle_clearance(poses, np.zeros((0, 2)), REAR, FRONT, HW) == math.inf


def test_the_rollout_is_the_env_car_over_a_planning_step():
    """Zero offsets (the horizon path itself, as the env hands it to Pure Pursuit) from the env's state at
    dt = the env's dt: the first planning step's 10 substeps are where the env's car went, in the car frame."""
    env = PathPlanningEnv({"env": {"observation": ["lidar", "horizon_path"], "start_speed": 1.5}})
    env.unwrapped.record_frames = True
    check = ClosedLoop(VehicleParams(), 0.8, 1.0, 0.01, 0.1)
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        for _ in range(6):  # a few steps in, with speed and steering built up
            obs, *_ = env.step(np.zeros(10, np.float32))
        e = env.unwrapped
        m = e.model
        x0, y0, th0 = m.x, m.y, m.theta
        check.v, check.steer = m.v, m.steer
        path = obs[108:].reshape(10, 2).astype(float)
        rows = check.rollout(path, np.zeros(10), 2.0)
        e.step(np.zeros(10, np.float32))
        sub = e.frame_data()["substeps"]  # (10, 4) world x, y, theta, v
        c, s = math.cos(th0), math.sin(th0)
        dx, dy = sub[:, 0] - x0, sub[:, 1] - y0
        car = np.column_stack([c * dx + s * dy, -s * dx + c * dy])
        # the observation's path is float32: the car drives it to ~1e-6 m of the env's float64 path
        np.testing.assert_allclose(rows[:10, :2], car, atol=2e-5)
        np.testing.assert_allclose(rows[:10, 3], sub[:, 3], atol=1e-6)


def run(seed: int, count: int, **params) -> bool:
    env = PathPlanningEnv({"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"]},
                           "obstacles": {"layout": "random", "count": count}})
    agent = LatticeAgent(env.obs_spec, 10, **params)
    obs, _ = env.reset(seed=seed)
    agent.reset()
    while True:
        obs, _, term, trunc, info = env.step(agent.act(obs))
        if term or trunc:
            return bool(info["episode_stats"]["collided"])


@pytest.mark.parametrize("seed, count", [(3000118, 3), (3000147, 3), (3000045, 4)])
def test_the_check_avoids_the_clipped_corners_of_the_model_only_lattice(seed, count):
    """Episodes where the model-only lattice clips a box it planned to clear (docs/nudging.md); with the check
    the car laps. Off by default: the model-only planner's plans are unchanged."""
    assert run(seed, count)
    assert not run(seed, count, closed_loop_checks=8, closed_loop_margin_m=0.15)


def test_rectangle_clearance_against_a_sampled_outline():
    """Independent: the distance to the densely sampled outline (points outside the car), on random poses."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.0, 4001)
    outline = np.vstack([np.column_stack([-REAR + t * (FRONT + REAR), np.full_like(t, -HW)]),
                         np.column_stack([-REAR + t * (FRONT + REAR), np.full_like(t, HW)]),
                         np.column_stack([np.full_like(t, -REAR), -HW + 2 * HW * t]),
                         np.column_stack([np.full_like(t, FRONT), -HW + 2 * HW * t])])
    for _ in range(20):
        pose = np.array([[*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi)]])
        c, s = math.cos(pose[0, 2]), math.sin(pose[0, 2])
        world = pose[0, :2] + outline @ np.array([[c, s], [-s, c]])
        pts = pose[0, :2] + rng.uniform(-1.5, 1.5, (30, 2))
        u = (pts - pose[0, :2]) @ np.array([c, s])
        w = (pts - pose[0, :2]) @ np.array([-s, c])
        pts = pts[(u < -REAR) | (u > FRONT) | (np.abs(w) > HW)]  # outside the car
        want = np.min(np.hypot(*(pts[:, None, :] - world[None, :, :]).transpose(2, 0, 1)))
        assert rectangle_clearance(pose, pts, REAR, FRONT, HW) == pytest.approx(want, abs=2e-4)
