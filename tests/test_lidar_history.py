"""Observation component `lidar_history` (env.lidar_history: k): the last k scans at the planning rate,
newest first, filled with the first scan after a reset. Checked against the scans a plain `lidar` env
gives on the same episode (same seed, same actions), step by step and across a reset; the lattice
planner reads its newest scan (the same plans as with `lidar`); the export's layout, the car-side
pipeline and the failure analysis' rebuilt observations follow."""
from __future__ import annotations


import numpy as np
import pytest

from agents.lattice import LatticeAgent, observation_slices
from envs.config import EnvConfig
from envs.path_env import PathPlanningEnv

BEAMS = 108
BOXES = {"obstacles": {"layout": "random", "count": 3}}


def env_with(observation, **env):
    return PathPlanningEnv({**BOXES, "env": {"predict_time": 2.0, "observation": observation, **env}})


def drive(env, seed: int, steps: int, action_rng: np.random.Generator):
    """Observations of `steps` planning steps with random offsets (reset when an episode ends)."""
    obs, _ = env.reset(seed=seed)
    out, resets = [obs], [0]
    for k in range(steps):
        obs, _, term, trunc, _ = env.step(action_rng.uniform(-0.3, 0.3, 10))
        if term or trunc:
            obs, _ = env.reset(seed=seed + 1 + k)
            resets.append(k + 1)
        out.append(obs)
    return np.array(out), resets


@pytest.mark.parametrize("k", [1, 3])
def test_history_is_the_scans_of_the_previous_steps_newest_first(k):
    plain = env_with(["lidar", "horizon_path"])
    hist = env_with(["horizon_path", "lidar_history"], lidar_history=k)
    assert hist.observation_space.shape == (20 + k * BEAMS,) and hist.obs_spec["lidar_history"] == k
    assert "lidar_history" not in plain.obs_spec
    ref, resets_a = drive(plain, 11, 40, np.random.default_rng(0))
    got, resets_b = drive(hist, 11, 40, np.random.default_rng(0))
    assert resets_a == resets_b
    scans = ref[:, :BEAMS]
    np.testing.assert_array_equal(got[:, :20], ref[:, BEAMS:])  # the same episode
    episode_start = 0
    for t in range(len(got)):
        if t in resets_a:
            episode_start = t
        for j in range(k):  # slot j: the scan j planning steps ago, the episode's first scan before it
            np.testing.assert_array_equal(got[t, 20 + j * BEAMS: 20 + (j + 1) * BEAMS], scans[max(t - j, episode_start)])
    if k == 1:  # k = 1 is today's lidar, value for value
        np.testing.assert_array_equal(got[:, 20:], scans)


def test_a_second_call_in_the_same_step_does_not_shift():
    env = env_with(["lidar_history"], lidar_history=2)
    env.reset(seed=3)
    env.step(np.zeros(10))
    first = env.observe()
    np.testing.assert_array_equal(env.observe(), first)
    assert not np.array_equal(first[:BEAMS], first[BEAMS:])  # the car moved: two different scans


def test_the_lattice_reads_the_newest_scan():
    spec = env_with(["lidar_history", "horizon_path"], lidar_history=3).obs_spec
    sl = observation_slices(spec)
    assert sl["lidar"] == slice(0, BEAMS) and sl["lidar_history"] == slice(0, 3 * BEAMS)
    assert sl["horizon_path"] == slice(3 * BEAMS, 3 * BEAMS + 20)
    plans = []
    for env in (env_with(["lidar", "horizon_path"]), env_with(["horizon_path", "lidar_history"], lidar_history=4)):
        agent = LatticeAgent(env.obs_spec, 10)
        obs, _ = env.reset(seed=5)
        acts = []
        for _ in range(80):
            a = agent.act(obs)
            acts.append(a)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        plans.append(np.array(acts))
    assert np.abs(plans[0]).max() > 0.2  # it passed boxes
    np.testing.assert_array_equal(plans[0], plans[1])


def test_depth_without_the_component_is_refused():
    with pytest.raises(ValueError, match="lidar_history 3 is only read by the observation component"):
        EnvConfig(lidar_history=3)
    with pytest.raises(ValueError, match="lidar_history"):
        EnvConfig(observation=["lidar_history"], lidar_history=0)


def test_export_layout_and_the_car_side_pipeline_keep_the_history(tmp_path):
    pytest.importorskip("onnx")
    from pwl.ros.policy import observation_layout
    from tests.helpers import car_side_planner

    env = env_with(["lidar_history", "horizon_path"], lidar_history=3)
    layout = observation_layout(env.obs_spec)
    assert [(c["name"], c["start"], c["size"]) for c in layout] == [("lidar_history", 0, 3 * BEAMS),
                                                                     ("horizon_path", 3 * BEAMS, 20)]
    planner = car_side_planner(tmp_path, env)
    obs, _ = env.reset(seed=2)
    for t in range(6):  # the env's scans and poses through the car-side observation
        m = env.model
        car = planner.observe(env.scan().astype(np.float32), (m.x, m.y, m.v, m.theta))
        np.testing.assert_allclose(car[:3 * BEAMS], obs[:3 * BEAMS], rtol=0, atol=0)
        obs, *_ = env.step(np.zeros(10))


def test_failure_analysis_rebuilds_the_history():
    from pwl.app.results.failures import obs_spec_of, record_observation

    env = env_with(["horizon_path", "lidar_history"], lidar_history=2)
    spec = obs_spec_of({"env": env.cfg.env.model_dump(mode="json", exclude_unset=True)})
    assert spec["lidar_history"] == 2 and spec["obs_dim"] == env.obs_spec["obs_dim"]
    obs, _ = env.reset(seed=4)
    frames, observations = [], []
    for _ in range(5):
        m = env.model
        frames.append({"lidar": env.scan().copy(), "horizon_path": env.horizon_path.copy(),
                       "x": m.x, "y": m.y, "theta": m.theta, "offsets": np.zeros(10)})
        observations.append(obs)
        obs, *_ = env.step(np.full(10, 0.1))
    for k in range(5):
        np.testing.assert_allclose(record_observation(frames, k, spec), observations[k], atol=1e-5)
