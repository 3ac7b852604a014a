"""Sensor and actuation realism, domain randomisation (envs/realism.py), against closed forms."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from envs.config import EnvConfigError
from envs.path_env import PathPlanningEnv
from envs.realism import LidarNoiseConfig, Realism
from envs.world import World
from pwl.core.interfaces import VehicleParams
from pwl.core.paths import SKIR

RACELINE = str(SKIR / "skir_raceline.csv")
NO_WALLS = {"raceline": RACELINE}  # a track without a map: nothing to hit


def make_env(env=None, track=None, obstacles=None, **sections):
    cfg = {"env": env or {}, **sections}
    if track is not None:
        cfg["track"] = track
    if obstacles is not None:
        cfg["obstacles"] = obstacles
    return PathPlanningEnv(cfg)


def true_scan(env):
    m = env.model
    return np.asarray(env.world.lidar.scan(m.x, m.y, m.theta), dtype=float)


class Scripted:
    """A controller that ignores the path: command k of `commands(k)` at its k-th call."""

    def __init__(self, commands):
        self.commands, self.k = commands, 0
        self.stats, self.debug = {}, {}

    def reset(self):
        self.k = 0

    def set_path(self, path):
        pass

    def control(self, state):
        self.k += 1
        return self.commands(self.k - 1)


# ------------------------------------------------------------------------------------------ lidar

def test_range_noise_has_the_configured_std():
    std = 0.05
    env = make_env({"lidar_noise": {"std_m": std}, "observation": ["lidar"]})
    residuals = []
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        truth = true_scan(env)
        inside = (truth > 0.5) & (truth < env.cfg.env.lidar_range - 0.5)  # no clipping at 0 or at max range
        residuals.append(obs.astype(float)[inside] - truth[inside])
    r = np.concatenate(residuals)
    assert len(r) > 3000
    assert abs(r.mean()) < 4 * std / math.sqrt(len(r))
    assert r.std() == pytest.approx(std, rel=0.05)  # the std estimate's relative error is ~1/sqrt(2n) ~ 1 %


def test_dropout_share_and_range_scale():
    env = make_env({"lidar_noise": {"dropout": 0.2, "range_scale": 0.9}, "observation": ["lidar"]})
    rmax = env.cfg.env.lidar_range
    dropped, total = 0, 0
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        truth = true_scan(env)
        assert (truth < rmax).all()  # skir is closed: every true beam returns
        obs = obs.astype(float)
        out = obs == np.float32(rmax)
        dropped, total = dropped + out.sum(), total + out.size
        np.testing.assert_allclose(obs[~out], 0.9 * truth[~out], rtol=1e-6)  # the others read 0.9 x the range
    share, sigma = dropped / total, math.sqrt(0.2 * 0.8 / total)
    assert abs(share - 0.2) < 4 * sigma


def test_angle_offset_shifts_the_hit_of_a_wall_at_a_known_angle():
    # a long wall x = 8 m ahead of a car at the origin heading +x: beam phi hits it at 8 / cos(phi)
    wall = np.array([[8.0, -200.0], [8.0, 200.0], [9.0, 200.0], [9.0, -200.0]])
    world = World([wall], VehicleParams(), 61, math.radians(120.0), 100.0, 0.0)
    car = SimpleNamespace(x=0.0, y=0.0, theta=0.0, steer=0.0, v=0.0)
    phi = world.lidar.angles
    for a in (0.0, 0.1, -0.25):
        r = Realism(noise=LidarNoiseConfig(angle_offset_rad=a))
        r.reset(world.lidar, car, np.random.default_rng(0), 100.0)
        np.testing.assert_allclose(r.sense(car), 8.0 / np.cos(phi + a), rtol=1e-9)
    # the mounting point stays on the car's axis: a scanner 0.5 m ahead, turned, sees the wall 7.5 m off
    world = World([wall], VehicleParams(), 61, math.radians(120.0), 100.0, 0.5)
    r = Realism(noise=LidarNoiseConfig(angle_offset_rad=0.2))
    r.reset(world.lidar, car, np.random.default_rng(0), 100.0)
    np.testing.assert_allclose(r.sense(car), 7.5 / np.cos(phi + 0.2), rtol=1e-9)


# ------------------------------------------------------------------------------------------ delays

def rollout(env, seed, steps):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(np.zeros(env.action_space.shape))
        out.append(obs)
    return np.array(out)


def test_observation_delay_gives_the_scan_of_k_steps_ago():
    k = 3
    plain = rollout(make_env({"observation": ["lidar"]}), 7, 12)  # zero offsets: the same drive either way
    delayed = rollout(make_env({"observation": ["lidar"], "observation_delay_s": k / 10}), 7, 12)
    for t in range(len(plain)):
        np.testing.assert_array_equal(delayed[t], plain[max(t - k, 0)])
    assert not np.array_equal(plain[k], plain[0])  # the car moved: the test can tell the scans apart


def steering_trace(env, seed=3, steps=6):
    trace = []
    drive = env.model.step

    def recording(steer, speed):
        drive(steer, speed)
        trace.append((env.model.steer, env.model.v))

    env.reset(seed=seed)
    env.model.step = recording
    for _ in range(steps):
        env.step(np.zeros(env.action_space.shape))
    return np.array(trace)


def test_control_delay_shifts_the_steering_trace_by_d_substeps():
    def commands(k):
        return 0.3 * math.sin(0.07 * k), 2.0

    traces = {}
    for d in (0, 4):
        env = make_env({"control_delay_s": d * 0.01, "random_start": False}, track=NO_WALLS)
        env.controller = Scripted(commands)
        traces[d] = steering_trace(env)
    plain, late = traces[0], traces[4]
    np.testing.assert_array_equal(late[:4], np.zeros((4, 2)))  # the reset state's commands: straight, at rest
    np.testing.assert_array_equal(late[4:], plain[:-4])
    assert np.abs(plain[:, 0]).max() > 0.1


def test_steer_gain_and_offset_give_the_closed_form_circle():
    gain, offset, delta = 1.1, 0.02, 0.2
    env = make_env({"random_start": False, "start_speed": 2.0,
                    "vehicle": {"steer_gain": gain, "steer_offset_rad": offset, "speed_gain": 0.9}}, track=NO_WALLS)
    env.controller = Scripted(lambda k: (delta, 2.0))
    env.record_trajectory = True
    env.reset(seed=0)
    for _ in range(10):  # the steering settles (0.24 rad at 3.2 rad/s: 0.075 s), the speed (0.8 per substep)
        env.step(np.zeros(env.action_space.shape))
    p = np.array(env.trajectory)
    assert env.model.steer == pytest.approx(gain * delta + offset, abs=1e-12)
    assert env.model.v == pytest.approx(0.9 * 2.0, abs=1e-8)  # the speed command scaled
    (x1, y1), (x2, y2), (x3, y3) = p[0], p[4], p[9]  # circumradius of three points on the arc
    a, b, c = math.dist(p[0], p[4]), math.dist(p[4], p[9]), math.dist(p[0], p[9])
    area = abs((x2 - x1) * (y3 - y1) - (x3 - x1) * (y2 - y1)) / 2
    radius = a * b * c / (4 * area)
    assert radius == pytest.approx(env.vehicle.wheelbase / math.tan(gain * delta + offset), rel=1e-6)


# ------------------------------------------------------------------------------------------ randomisation

DR = {"lidar_noise.std_m": [0.0, 0.05], "control_delay_s": [0.0, 0.03], "vehicle.steer_gain": [0.9, 1.1]}


def test_randomize_draws_within_ranges_reproducibly():
    env = make_env({"randomize": DR}, obstacles={"layout": "random", "count": 3})
    draws = []
    for seed in range(30):
        _, info = env.reset(seed=seed)
        assert set(info["randomize"]) == set(DR)
        for key, (lo, hi) in DR.items():
            assert lo <= info["randomize"][key] <= hi
        draws.append(info["randomize"])
    again = make_env({"randomize": DR}, obstacles={"layout": "random", "count": 3})
    for seed in (0, 5, 29):
        assert again.reset(seed=seed)[1]["randomize"] == draws[seed]
    gains = [d["vehicle.steer_gain"] for d in draws]
    assert len(set(gains)) == 30 and min(gains) < 0.95 and max(gains) > 1.05
    # the start and the boxes are drawn first: the same episodes as without randomisation
    plain = make_env({}, obstacles={"layout": "random", "count": 3})
    for seed in (0, 5):
        a, b = plain.reset(seed=seed)[1], env.reset(seed=seed)[1]
        assert a["start_s"] == b["start_s"]
        np.testing.assert_array_equal(a["obstacles"], b["obstacles"])


def test_the_spec_records_the_ranges_only_when_set():
    assert "randomize" not in make_env({}).obs_spec
    assert make_env({"randomize": DR}).obs_spec["randomize"] == DR


@pytest.mark.parametrize("randomize, expect", [
    ({"lidar_noise.sigma": [0, 1]}, "unknown env key 'lidar_noise.sigma'"),
    ({"wheels": [0, 1]}, "unknown env key 'wheels'"),
    ({"vehicle.model": [0, 1]}, "env.vehicle.model is not numeric"),
    ({"random_start": [0, 1]}, "env.random_start is not numeric"),
    ({"speed": [1, 2]}, "env.speed is not numeric"),
    ({"lidar_beams": [10, 20]}, "env.lidar_beams cannot be randomised"),
    ({"lidar_noise.dropout": [0.5, 0.2]}, "not a range"),
    ({"lidar_noise.dropout": [0.0, 1.5]}, "env.lidar_noise.dropout: 1.5 is out of bounds"),
    ({"vehicle.mu": [0.8, 1.0]}, "single_track"),
])
def test_bad_randomize_keys_are_refused_in_one_line(randomize, expect):
    with pytest.raises(EnvConfigError) as e:
        make_env({"randomize": randomize})
    assert expect in str(e.value) and "\n" not in str(e.value)


def test_single_track_mass_and_friction_are_drawn():
    env = make_env({"vehicle": {"model": "single_track"}, "randomize": {"vehicle.mu": [0.5, 0.7],
                                                                       "vehicle.m": [3.0, 4.0]}})
    _, info = env.reset(seed=1)
    assert env.model.sp.mu == info["randomize"]["vehicle.mu"] and 0.5 <= env.model.sp.mu <= 0.7
    assert env.model.sp.m == info["randomize"]["vehicle.m"] and 3.0 <= env.model.sp.m <= 4.0


# ------------------------------------------------------------------------------------------ defaults

def episode(env, seed):
    env.reset(seed=seed)
    done, rewards = False, []
    while not done:
        obs, r, te, tr, info = env.step(np.zeros(env.action_space.shape))
        rewards.append(r)
        done = te or tr
    return obs, rewards, info["episode_stats"]


def test_explicit_defaults_and_a_degenerate_randomisation_change_nothing():
    base = {"time_limit_s": 3.0}
    plain = make_env(base, obstacles={"layout": "random", "count": 3})
    assert plain._realism is None
    explicit = make_env({**base, "lidar_noise": {"std_m": 0.0}, "observation_delay_s": 0.0, "control_delay_s": 0.0,
                         "vehicle": {"steer_gain": 1.0, "steer_offset_rad": 0.0, "speed_gain": 1.0}},
                        obstacles={"layout": "random", "count": 3})
    assert explicit._realism is None
    degenerate = make_env({**base, "randomize": {"vehicle.steer_gain": [1.0, 1.0]}},
                          obstacles={"layout": "random", "count": 3})
    assert degenerate._realism is not None
    for seed in (2, 9):
        a, b, c = episode(plain, seed), episode(explicit, seed), episode(degenerate, seed)
        for other in (b, c):
            np.testing.assert_array_equal(a[0], other[0])
            assert a[1] == other[1]
            assert a[2] == other[2]


# ------------------------------------------------------------------------------------------ records, robustness

def quick_run(tmp_path, name, **env):
    """A 2-episode eval of the zero agent on skir (2 s each, 2 random boxes), steps saved; the run folder."""
    import yaml

    from pwl.app.pipeline.run import main

    out = tmp_path / name
    data = {"name": name, "output": str(out), "stages": ["eval"], "seed": 0,
            "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": RACELINE},
            "obstacles": {"layout": "random", "count": 2}, "env": {"time_limit_s": 2.0, **env},
            "agent": {"name": "zero"},
            "eval": {"episodes": 2, "video": False, "save_steps": True, "progress_bar": False, "seed": 40}}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))  # randomize draws in the file's order
    assert main([str(path)]) == 0
    return out


@pytest.mark.usefixtures("fresh_log_handler")
def test_the_draws_go_into_episodes_csv_and_the_steps_meta(tmp_path):
    import pandas as pd

    from pwl.app.results.steps import load_steps

    plain = pd.read_csv(quick_run(tmp_path, "plain") / "episodes.csv")
    assert not [c for c in plain.columns if c.startswith("dr_")]
    run = quick_run(tmp_path, "dr", randomize=DR)
    rows = pd.read_csv(run / "episodes.csv")
    assert list(rows.columns[:len(plain.columns)]) == list(plain.columns)  # appended after every other column
    assert list(rows.columns[len(plain.columns):]) == [f"dr_{k}" for k in DR]  # in the config's order
    env = make_env({"time_limit_s": 2.0, "randomize": DR}, obstacles={"layout": "random", "count": 2})
    for ep in range(2):  # the env's own draws for the episode's seed (an independent reset)
        drawn = env.reset(seed=40 + ep)[1]["randomize"]
        for key, value in drawn.items():
            assert rows[f"dr_{key}"][ep] == pytest.approx(value, rel=1e-12)
        meta = load_steps(run / "steps" / f"{ep:03d}.npz").meta
        assert meta["randomize"] == pytest.approx(drawn, rel=1e-12)
        assert meta["seed"] == 40 + ep


def test_a_policy_trained_with_randomisation_loads_without_it():
    from agents.policy import check_obs_spec

    check_obs_spec(make_env({"randomize": DR}).obs_spec, make_env({}).obs_spec)
    check_obs_spec(make_env({}).obs_spec, make_env({"randomize": DR}).obs_spec)


def independent_cell(env_cfg, seeds):
    """Lap and collision rates of the zero agent on those seeds, from the env directly."""
    env = make_env({"time_limit_s": 2.0, **env_cfg}, obstacles={"layout": "random", "count": 2})
    laps, hits = [], []
    for seed in seeds:
        *_, stats = episode(env, seed)
        laps.append(stats["lap_completed"])
        hits.append(stats["collided"])
    return float(np.mean(laps)), float(np.mean(hits))


@pytest.mark.usefixtures("fresh_log_handler")
def test_robustness_grid_matches_the_env_cell_by_cell(tmp_path, capsys):
    import pandas as pd

    from pwl.app.results.robustness import main

    run = quick_run(tmp_path, "base", randomize=DR)  # the run's randomisation is off in the cells
    out = tmp_path / "rob"
    assert main([str(run), "--grid", "vehicle.steer_offset_rad=0,0.6", "env.control_delay_s=0.05",
                 "-n", "2", "--seed", "7", "-o", str(out)]) == 0
    table = pd.read_csv(out / "robustness.csv", dtype={"value": str})
    assert list(table.columns) == ["setting", "value", "episodes", "lap_rate", "collision_rate", "lap_time_s"]
    assert list(zip(table.setting, table.value)) == [("vehicle.steer_offset_rad", "0"),
                                                     ("vehicle.steer_offset_rad", "0.6"), ("control_delay_s", "0.05")]
    settings = [{"vehicle": {"steer_offset_rad": 0.0}}, {"vehicle": {"steer_offset_rad": 0.6}},
                {"control_delay_s": 0.05}]
    for row, cfg in zip(table.itertuples(), settings):
        assert row.episodes == 2
        assert (row.lap_rate, row.collision_rate) == independent_cell(cfg, [7, 8])
    assert table.collision_rate[1] > 0  # 0.6 rad of offset: the car turns left even at full right lock, into a wall
    assert (out / "robustness.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    full = tmp_path / "full"
    assert main([str(run), "--grid", "vehicle.steer_offset_rad=0,0.3", "lidar_noise.std_m=0,0.1", "--full",
                 "-n", "1", "-o", str(full)]) == 0
    table = pd.read_csv(full / "robustness.csv", dtype={"value": str})
    assert list(table.value) == ["0,0", "0,0.1", "0.3,0", "0.3,0.1"]
    assert (table.setting == "vehicle.steer_offset_rad,lidar_noise.std_m").all()


@pytest.mark.usefixtures("fresh_log_handler")
@pytest.mark.parametrize("args, expect", [
    (["--grid", "wheels=1,2"], "env.wheels"),
    (["--grid", "lidar_noise.std_m=a"], "is not a number"),
    (["--grid", "lidar_noise.std_m=-1"], "env.lidar_noise.std_m"),
    (["--grid", "control_delay_s"], "give key=v1,v2"),
    (["--grid", "control_delay_s=0", "control_delay_s=1"], "given twice"),
    (["--grid", "control_delay_s=0", "-n", "0"], "--episodes"),
    (["--grid", "control_delay_s=nan"], "not a finite number"),
])
def test_robustness_bad_inputs(tmp_path, capsys, args, expect):
    from pwl.app.results.robustness import main

    run = quick_run(tmp_path, "base")
    capsys.readouterr()
    out = tmp_path / "rob"
    assert main([str(run), *args, "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert expect in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not out.exists()
    assert main([str(tmp_path / "nowhere"), "--grid", "control_delay_s=0", "-o", str(out)]) == 2
    assert "no such run folder" in capsys.readouterr().err and not out.exists()


def test_nudge_random_dr_is_nudge_random_with_randomisation_and_the_dropout_filter():
    from pwl.app.pipeline.config import load_experiment

    dr = load_experiment("assets/experiments/nudge_random_dr.yaml")
    plain = load_experiment("assets/experiments/nudge_random.yaml")
    assert dr.env.randomize == {"lidar_noise.std_m": (0.0, 0.05), "lidar_noise.dropout": (0.0, 0.05),
                                "control_delay_s": (0.0, 0.03), "vehicle.steer_gain": (0.9, 1.1)}
    a, b = dr.model_dump(), plain.model_dump()
    assert dr.env.lidar_filter == "fill_dropouts"
    a["env"]["randomize"], a["env"]["lidar_filter"] = {}, "none"
    for key in ("name", "output"):
        a.pop(key), b.pop(key)
    assert a == b


def test_nudge_random_classify_dr_is_the_classifier_with_the_same_randomisation():
    from pwl.app.pipeline.config import load_experiment

    dr = load_experiment("assets/experiments/nudge_random_classify_dr.yaml")
    plain = load_experiment("assets/experiments/nudge_random_classify.yaml")
    ppo_dr = load_experiment("assets/experiments/nudge_random_dr.yaml")
    assert dr.env.randomize == ppo_dr.env.randomize and dr.env.lidar_filter == "fill_dropouts"
    a, b = dr.model_dump(), plain.model_dump()
    a["env"]["randomize"], a["env"]["lidar_filter"] = {}, "none"
    for key in ("name", "output"):
        a.pop(key), b.pop(key)
    assert a == b
