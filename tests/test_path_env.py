"""The gymnasium env: API contract, determinism, episode logic, and zero-offset Pure Pursuit laps."""
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import pwl  # noqa: F401  (registers the env)
from envs.path_env import PathPlanningEnv
from helpers import write_circle_track


def run(env, seed, policy=None):
    obs, _ = env.reset(seed=seed)
    done = False
    while not done:
        a = np.zeros(env.action_space.shape) if policy is None else policy(obs)
        obs, r, term, trunc, info = env.step(a)
        done = term or trunc
    return info["episode_stats"]


def test_gym_make_defaults_and_check_env():
    env = gym.make("pwl/PathPlanning-v0")
    assert env.observation_space.shape == (108 + 20 + 2,)
    assert env.action_space.shape == (10,)
    check_env(env.unwrapped, skip_render_check=True)
    env_r = gym.make("pwl/PathPlanning-v0", render_mode="rgb_array")
    env_r.reset(seed=0)
    env_r.step(np.zeros(10))
    img = env_r.render()
    assert img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] == 3


def test_observation_layout():
    env = PathPlanningEnv()
    obs, _ = env.reset(seed=3)
    u = env
    np.testing.assert_allclose(obs[:108], u.world.lidar.scan(u.model.x, u.model.y, u.model.theta), rtol=1e-6)
    local = obs[108:128].reshape(10, 2)
    np.testing.assert_allclose(local, u.local_horizon_path, atol=1e-5)
    assert local[0, 0] == pytest.approx(0.0, abs=0.05)  # the horizon starts at the car
    assert np.hypot(*np.diff(local, axis=0).T).sum() == pytest.approx(2.0, rel=0.02)  # 1 s at 2 m/s
    np.testing.assert_allclose(obs[128:], [u.model.x, u.model.y], rtol=1e-6)
    env2 = PathPlanningEnv({"env": {"observation": ["horizon_path"], "predict_time": 2.0}})
    obs2, _ = env2.reset(seed=0)
    assert obs2.shape == (20,)
    assert np.hypot(*np.diff(obs2.reshape(10, 2), axis=0).T).sum() == pytest.approx(4.0, rel=0.02)


def test_the_obs_specs_size_of_every_component_is_the_observations():
    """obs_spec's obs_dim comes from the config alone (envs/observations.py `component_size`, so a run folder's
    config gives it without an env): each component's entry count equals what the env's observation holds."""
    from envs.observations import COMPONENTS, component_size

    for name in COMPONENTS:
        history = {"lidar_history": 3} if name == "lidar_history" else {}
        env = PathPlanningEnv({"env": {"observation": [name], "lidar_beams": 54, "horizon": 7, **history}})
        obs, _ = env.reset(seed=0)
        assert obs.shape == env.observation_space.shape == (component_size(name, env.cfg.env),), name
        assert env.obs_spec["obs_dim"] == obs.shape[0], name


def test_every_reader_of_the_obs_spec_places_each_component_where_the_env_puts_it():
    """The lattice's slices (agents/lattice.py), an export's layout (pwl/ros/policy.py) and the env agree
    (pwl/core/obs_layout.py): each component's part of the observation is that component's own value."""
    from agents.lattice import observation_slices
    from envs.observations import COMPONENTS
    from pwl.ros.policy import observation_layout

    names = list(COMPONENTS)
    env = PathPlanningEnv({"env": {"observation": names, "lidar_beams": 54, "horizon": 7, "lidar_history": 2,
                                   "moving_objects": 2}})
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.full(7, 0.1))
    slices, layout = observation_slices(env.obs_spec), observation_layout(env.obs_spec)
    assert [e["name"] for e in layout] == names
    for entry, component in zip(layout, env.observe.components):
        part = slice(entry["start"], entry["start"] + entry["size"])
        assert slices[entry["name"]] == part
        np.testing.assert_array_equal(obs[part], np.asarray(component.value(), dtype=np.float32), err_msg=entry["name"])


def test_prev_offsets_are_the_clipped_offsets_of_the_last_step():
    """`prev_offsets`: zeros after reset, then exactly the (clipped) offsets the env applied last."""
    env = PathPlanningEnv({"env": {"observation": ["prev_offsets", "horizon_path"], "max_offset": 0.5}})
    obs, _ = env.reset(seed=1)
    assert obs.shape == (30,) and not obs[:10].any()
    assert env.observation_space.low[:10].tolist() == [-0.5] * 10
    action = np.linspace(-0.8, 0.8, 10)
    obs, *_ = env.step(action)
    np.testing.assert_allclose(obs[:10], np.clip(action, -0.5, 0.5), rtol=1e-6)
    obs, *_ = env.step(np.zeros(10))
    assert not obs[:10].any()
    obs, _ = env.reset(seed=2)
    assert not obs[:10].any()


def test_same_seed_same_episode_and_seeds_differ():
    env = PathPlanningEnv({"obstacles": {"layout": "random", "count": 3}})
    o1, i1 = env.reset(seed=7)
    o2, i2 = env.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(i1["obstacles"], i2["obstacles"])
    _, i3 = env.reset(seed=8)
    assert not np.allclose(i1["obstacles"], i3["obstacles"])
    # unseeded resets continue the generator: a new layout each episode
    _, i4 = env.reset()
    _, i5 = env.reset()
    assert not np.allclose(i4["obstacles"], i5["obstacles"])


def test_reward_terms_and_action_checks():
    env = PathPlanningEnv({"env": {"reward": {"offset_l1": 1.0}}})
    env.reset(seed=0)
    o = np.full(10, 0.05)
    _, r, term, trunc, info = env.step(o)
    t = info["reward_terms"]
    assert t["survival"] == pytest.approx(10.0)  # 100 per simulated second, 10 substeps of 0.01 s
    assert t["offset_l2"] == pytest.approx(-np.linalg.norm(o))
    assert t["offset_l1"] == pytest.approx(-0.5)
    assert r == pytest.approx(sum(t.values()))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.full(10, np.nan))
    with pytest.raises(ValueError, match="10 offsets"):
        env.step(np.zeros(3))
    _, _, _, _, info = env.step(np.full(10, 50.0))  # clipped to max_offset
    assert info["reward_terms"]["offset_l2"] == pytest.approx(-np.sqrt(10.0))


def test_collision_terminates_with_penalty():
    env = PathPlanningEnv()
    env.reset(seed=0)
    info = {}
    for _ in range(200):  # hard left: into a wall
        _, r, term, trunc, info = env.step(np.ones(10))
        if term or trunc:
            break
    assert term and info["collided"]
    assert info["reward_terms"]["collision"] == -1000.0
    assert info["episode_stats"]["collided"] and not info["episode_stats"]["lap_completed"]


def test_time_limit_truncates():
    env = PathPlanningEnv({"env": {"time_limit_s": 1.0}})
    env.reset(seed=0)
    for k in range(10):
        _, _, term, trunc, _ = env.step(np.zeros(10))
    assert trunc and not term


def test_zero_offset_pure_pursuit_laps_skir():
    env = PathPlanningEnv()
    stats = [run(env, seed) for seed in range(20)]
    laps = sum(s["lap_completed"] for s in stats)
    assert laps >= 19
    assert np.mean([s["mean_cte_m"] for s in stats]) < 0.1
    lap_times = [s["lap_time_s"] for s in stats if s["lap_completed"]]
    assert np.mean(lap_times) == pytest.approx(env.ref.length / 2.0, rel=0.05)  # 2 m/s


def test_obstacles_on_the_racing_line_are_real():
    env = PathPlanningEnv({"obstacles": {"layout": "4obs"}})
    stats = [run(env, seed) for seed in range(10)]
    assert sum(s["collided"] for s in stats) >= 8
    assert all(np.isfinite(s["min_clearance_m"]) for s in stats)


def test_start_pose_never_on_an_obstacle():
    env = PathPlanningEnv({"obstacles": {"layout": "4obs"}})
    for seed in range(30):
        env.reset(seed=seed)
        assert not env.world.car_collides()
        assert env.world.obstacle_clearance(near=np.inf) > 0.5


def test_any_track_ring_both_directions(tmp_path):
    for ccw in (True, False):
        folder = tmp_path / ("ccw" if ccw else "cw")
        folder.mkdir()
        yaml_path, csv = write_circle_track(folder, ccw=ccw)
        env = PathPlanningEnv({"track": {"map": str(yaml_path), "raceline": str(csv)}})
        stats = [run(env, seed) for seed in range(3)]
        assert all(s["lap_completed"] for s in stats)
        assert np.mean([s["mean_cte_m"] for s in stats]) < 0.1


def test_bad_config_errors():
    with pytest.raises(Exception, match="planner_hz"):
        PathPlanningEnv({"env": {"planner_hz": -1}})
    with pytest.raises(Exception, match="whole number"):
        PathPlanningEnv({"env": {"planner_hz": 30}})
    with pytest.raises(Exception, match="bogus"):
        PathPlanningEnv({"env": {"bogus": 1}})
    with pytest.raises(Exception, match="allowed: none, random"):
        PathPlanningEnv({"obstacles": {"layout": "7obs"}})
    with pytest.raises(Exception, match="unknown controller"):
        PathPlanningEnv({"controller": {"name": "nope"}})


def test_pool_weights_set_the_draw_frequencies_and_unknown_names_are_refused():
    """track.weights {skir: 3}: skir is drawn ~3/4 of the resets of a 2-track pool (binomial bound), an
    unnamed track keeps weight 1, and a name that is not in the pool is a one-line TrackError."""
    from pwl.core.track import TrackError

    pool = {"pool": ["assets/tracks/skir", "assets/tracks/heldout"]}
    env = PathPlanningEnv({"track": {**pool, "weights": {"skir": 3.0}}})
    draws = []
    for k in range(400):
        env.reset(seed=k)
        draws.append(env.track.name == "skir")
    assert abs(np.mean(draws) - 0.75) < 4 * np.sqrt(0.75 * 0.25 / 400)
    with pytest.raises(TrackError, match="nowhere not in the pool"):
        PathPlanningEnv({"track": {**pool, "weights": {"nowhere": 2.0}}})


def test_a_track_named_by_its_raceline_alone_gets_no_default_map():
    """`track: {raceline: Y}` drives Y without walls, not on skir's map (whose default used to fill in)."""
    heldout = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "heldout" / "heldout_raceline.csv"
    env = PathPlanningEnv({"track": {"raceline": str(heldout)}})
    assert env.cfg.track.map is None and env.track.occupancy is None and not env.track.walls
    env.reset(seed=0)
    assert np.all(env.scan() == env.world.lidar.max_range)  # nothing to see: no walls


@pytest.mark.parametrize("config, expect", [({"env": 5}, "env config: env: Input should be a valid dictionary"),
                                            ({"foo": 1}, "env config: foo: Extra inputs"),
                                            ({"env": {"horizon": 0}}, "env config: env.horizon"),
                                            ([1, 2], "must be a mapping of sections")])
def test_gym_make_config_errors_are_one_line(config, expect):
    import envs  # noqa: F401  (registers the id)
    from envs.config import EnvConfigError

    with pytest.raises(EnvConfigError) as e:
        gym.make("pwl/PathPlanning-v0", config=config)
    assert expect in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("vx", [0.0, -3.0])
def test_a_raceline_whose_speeds_are_driven_must_move_forward(tmp_path, vx):
    from pwl.core.track import TrackError, read_raceline_csv

    skir = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir"
    rows = read_raceline_csv(skir / "skir_raceline.csv")
    rows[:, 5] = vx
    np.savetxt(tmp_path / "r.csv", rows, delimiter="; ", fmt="%.7f")
    track = {"map": str(skir / "skir_map.yaml"), "raceline": str(tmp_path / "r.csv")}
    with pytest.raises(TrackError, match="speeds .vx_mps. go down to"):
        PathPlanningEnv({"track": track, "env": {"speed": None}})
    PathPlanningEnv({"track": track, "env": {"speed": 2.0}}).close()  # a fixed speed never reads them


def test_step_after_the_episode_ended_needs_a_reset():
    env = PathPlanningEnv({"env": {"time_limit_s": 0.3}})
    env.reset(seed=0)
    ended = False
    while not ended:
        _, _, term, trunc, _ = env.step(np.zeros(env.action_space.shape))
        ended = term or trunc
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(env.action_space.shape))
    env.reset(seed=1)
    env.step(np.zeros(env.action_space.shape))  # a fresh episode steps again


@pytest.mark.parametrize("env_cfg, expect", [({"observation": ["pose", "pose"]}, "pose listed twice"),
                                             ({"time_limit_s": 0.01}, "shorter than one planning step")])
def test_env_settings_that_make_no_sense_are_refused(env_cfg, expect):
    from envs.config import EnvConfigError

    with pytest.raises(EnvConfigError, match=expect):
        PathPlanningEnv({"env": env_cfg})


def test_lateral_acceleration_past_what_tyres_hold_is_warned_once(monkeypatch):
    import logging
    import math

    import envs.episode_stats as episode_stats

    monkeypatch.setattr(episode_stats, "_warned", set())
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("pwl")
    logger.addHandler(handler)
    try:
        env = PathPlanningEnv({"env": {"time_limit_s": 8.0}})
        stats = run(env, 0)
        # the default 2 m/s on skir: at most v^2 tan(max_steer) / L, here ~2.8 m/s^2, under mu g
        assert 1.0 < stats["max_lat_accel_mps2"] <= 4.0 * math.tan(env.vehicle.max_steer) / env.vehicle.wheelbase
        assert records == []
        fast = PathPlanningEnv({"env": {"speed": 7.0, "time_limit_s": 4.0}})
        for seed in (0, 1):
            stats = run(fast, seed)
            assert stats["max_lat_accel_mps2"] > episode_stats.TYRE_MU * episode_stats.GRAVITY
        assert len(records) == 1  # once per process
        msg = records[0].getMessage()
        assert records[0].levelno == logging.WARNING and "lateral acceleration" in msg and "env.speed" in msg
        assert "m/s^2" in msg and "above the 10.3 m/s^2" in msg
    finally:
        logger.removeHandler(handler)
