"""The lattice planner on synthetic scans (closed-form ray casting in a straight corridor) and in the env."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.lattice import LatticeAgent, LatticeError, observation_slices
from helpers import run_episode
from pwl.core import registry
from pwl.core.interfaces import VehicleParams

BEAMS, FOV, RANGE, H, LENGTH = 108, 270.0, 30.0, 10, 4.0
HALF = 1.0  # corridor walls at y = +-HALF
VEH = VehicleParams()
SPEC = {"observation": ["lidar", "horizon_path"], "lidar_beams": BEAMS, "lidar_fov_deg": FOV, "lidar_range": RANGE,
        "lidar_offset": 0.0, "horizon": H, "predict_time": 2.0, "speed": 2.0, "max_offset": 1.0, "planner_hz": 10.0,
        "vehicle": {"lf": VEH.lf, "lr": VEH.lr, "width": VEH.width, "length": VEH.length}}


def ray_box(angles: np.ndarray, lo: tuple[float, float], hi: tuple[float, float]) -> np.ndarray:
    """Distance from the origin along each angle to an axis-aligned box [lo, hi] (slab method; inf: miss)."""
    d = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.array(lo)[None] - 0.0) / d
        t2 = (np.array(hi)[None] - 0.0) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((tmax >= np.maximum(tmin, 0.0)) & (tmin > 0), tmin, np.inf)


def corridor_scan(boxes: list[tuple[float, float, float, float]] = ()) -> np.ndarray:
    """Ranges from (0, 0) heading +x in a corridor |y| < HALF with boxes (x0, y0, x1, y1)."""
    a = np.radians(np.linspace(-FOV / 2, FOV / 2, BEAMS))
    s = np.sin(a)
    with np.errstate(divide="ignore"):
        walls = np.where(s > 1e-9, HALF / s, np.where(s < -1e-9, -HALF / s, np.inf))
    r = walls
    for x0, y0, x1, y1 in boxes:
        r = np.minimum(r, ray_box(a, (x0, y0), (x1, y1)))
    return np.minimum(r, RANGE)


def observation(scan: np.ndarray) -> np.ndarray:
    path = np.column_stack([np.linspace(0.0, LENGTH, H), np.zeros(H)])
    return np.concatenate([scan, path.ravel()])


def box(cx: float, cy: float, size: float = 0.35) -> tuple[float, float, float, float]:
    return (cx - size / 2, cy - size / 2, cx + size / 2, cy + size / 2)


def at(plan: np.ndarray, x: float) -> float:
    return float(np.interp(x, np.linspace(0.0, LENGTH, H), plan))


def test_empty_corridor_gives_zero_offsets():
    agent = LatticeAgent(SPEC, H)
    plan = agent.act(observation(corridor_scan()))
    assert plan.shape == (H,)
    np.testing.assert_allclose(plan, 0.0, atol=1e-12)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_box_dead_ahead_is_passed_on_the_side_with_more_room(side):
    """A box centred 0.2 m to one side of the path, 2.5 m ahead: the room is 1.0 - 0.375 = 0.625 m on
    the far side and 1.0 - 0.025 = 0.975 m on the near side... of the box's *edges*: the wide side is
    the one away from the box centre. The plan must bend that way and clear the box by the margin."""
    cy = -0.2 * side  # box offset to the right for side = +1: more room on the left
    agent = LatticeAgent(SPEC, H)
    plan = agent.act(observation(corridor_scan([box(2.5, cy)])))
    edge = cy + side * 0.175  # the box edge facing the roomy side
    o = at(plan, 2.5)
    assert side * o > 0
    # The car's body (half width) clears that edge by at least the margin (grid resolution 0.04 m).
    assert side * (o - edge) - VEH.width / 2 >= agent.params.margin_m - 0.045
    # ... and stays inside the corridor.
    assert np.all(np.abs(plan) + VEH.width / 2 < HALF)
    assert agent.last["box_clearance"] >= agent.params.margin_m - 0.045


def test_blocked_corridor_gives_the_least_bad_plan():
    """A barrier across the corridor leaves a 0.25 m slot at the left wall (narrower than the car):
    no plan is collision-free; the least bad one heads for the slot instead of raising."""
    agent = LatticeAgent(SPEC, H)
    barrier = (2.4, -HALF, 2.6, HALF - 0.25)
    plan = agent.act(observation(corridor_scan([barrier])))
    assert np.all(np.isfinite(plan)) and plan.shape == (H,)
    assert agent.last["clearance"] < agent.params.margin_m  # it knows the plan collides
    assert at(plan, 2.5) > 0.4  # towards the slot


def test_needs_lidar_and_horizon_path():
    with pytest.raises(LatticeError, match="lidar"):
        LatticeAgent({**SPEC, "observation": ["horizon_path", "pose"]}, H)


def test_observation_slices_follow_the_component_order():
    sl = observation_slices({**SPEC, "observation": ["pose", "lidar", "horizon_path"]})
    assert sl == {"pose": slice(0, 2), "lidar": slice(2, 2 + BEAMS), "horizon_path": slice(2 + BEAMS, 2 + BEAMS + 20)}


def test_laps_skir_with_random_boxes():
    """Closed loop in the env (sees only lidar + horizon path): 3 random boxes, two unseen seeds."""
    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"]},
                           "obstacles": {"layout": "random", "count": 3}})
    agent = registry.make("agent", "lattice", obs_spec=env.obs_spec, action_dim=H)
    for seed in (7_777_001, 7_777_002):
        stats = run_episode(env, agent, seed)
        assert stats["lap_completed"], seed
        assert stats["lap_time_s"] < 1.10 * 15.59
        assert math.isfinite(stats["min_clearance_m"])


def test_smoothness_figure_and_reward_term():
    """A zig-zag plan +-a: every second difference is +-4a, so the figure is 4a and the term -c * 8 * 4a."""
    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"env": {"reward": {"smoothness": 2.0}}})
    env.reset(seed=0)
    a = 0.05
    zigzag = a * (-1.0) ** np.arange(H)
    _, _, _, _, info = env.step(zigzag)
    assert info["reward_terms"]["smoothness"] == pytest.approx(-2.0 * (H - 2) * 4 * a)
    _, _, _, _, info = env.step(np.linspace(0.0, 0.3, H))  # a straight ramp has no second difference
    assert info["reward_terms"]["smoothness"] == pytest.approx(0.0, abs=1e-12)
    assert env.episode_stats(False, False)["mean_offset_d2_m"] == pytest.approx(4 * a / 2)


def _nudge_exp(tmp_path, **collect):
    from pwl.app.pipeline.config import load_experiment

    sets = [f"output={tmp_path}", "obstacles.count=3", "train.collect.progress_bar=false",
            "train.bc.progress_bar=false"] + [f"train.collect.{k}={v}" for k, v in collect.items()]
    return load_experiment("assets/experiments/nudge_random.yaml", sets)


def test_collect_labels_are_the_experts_offsets(tmp_path):
    """Noise off, one episode: a fresh lattice planner fed the stored observations in order gives the
    stored labels exactly, and the car was driven by them (the labels bend around the boxes)."""
    from agents.bc import CollectParams, collect
    from envs.path_env import PathPlanningEnv

    exp = _nudge_exp(tmp_path)
    env = PathPlanningEnv(exp.env_config())
    params = CollectParams(steps=120, steer_noise=0.0, max_episode_steps=120, expert="lattice", progress_bar=False)
    data = collect(exp, env, params, seed=3)
    assert data["expert"].shape == (120, H) and int(data["episodes"]) == 1
    replay = LatticeAgent(env.obs_spec, H)
    np.testing.assert_allclose(np.array([replay.act(o) for o in data["obs"]]), data["expert"], atol=1e-5)
    assert np.abs(data["expert"]).max() > 0.3  # it nudged


def test_bc_learns_the_lattice_labels(tmp_path):
    """Small budget, real threshold: BC's validation L1 on held-out lattice labels drops below a
    half of the labels' own mean |offset| (predicting zero scores 1.0 of it)."""
    from agents.bc import BCParams, CollectParams, collect, train_bc
    from agents.networks import Actor
    from envs.path_env import PathPlanningEnv
    import torch

    exp = _nudge_exp(tmp_path)
    env = PathPlanningEnv(exp.env_config())
    data = collect(exp, env, CollectParams(steps=2500, expert="lattice", progress_bar=False), seed=1)
    torch.manual_seed(0)
    actor = Actor(data["obs"].shape[1], H)
    rows = train_bc(actor, data["obs"], data["expert"], BCParams(samples=150_000, target="expert", eval_episodes=0,
                                                                 eval_every=150_000, progress_bar=False),
                    torch.Generator().manual_seed(0))
    scale = float(np.abs(data["expert"]).mean())
    assert rows[-1]["val_loss"] < scale / 2, (rows[-1]["val_loss"], scale)


def test_dagger_labels_what_the_policy_visits_and_aggregates(tmp_path):
    """DAgger rounds: the policy drives (beta 0), every visited observation is labelled by the
    planner (a fresh planner fed the first episode's observations in order gives the same labels),
    the data set grows by `steps` per round, and the union is returned (what BC trained on)."""
    import torch

    from agents.dagger import DaggerParams, dagger, rollout
    from agents.networks import Actor
    from envs.path_env import PathPlanningEnv

    exp = _nudge_exp(tmp_path)
    env = PathPlanningEnv(exp.env_config())
    torch.manual_seed(0)
    actor = Actor(env.observation_space.shape[0], H)
    obs, labels, stats = rollout(env, actor, LatticeAgent(env.obs_spec, H), 80, np.random.default_rng(0), beta=0.0)
    assert obs.shape == (80, env.observation_space.shape[0]) and labels.shape == (80, H)
    with torch.no_grad():  # the untrained actor drove: its actions are not the labels
        assert np.abs(actor(torch.as_tensor(obs)).numpy() - labels).max() > 1e-3
    # the first episode (it ends where the car-frame horizon path jumps: a reset), replayed in order
    end = next((i for i in range(1, 80) if np.abs(obs[i, 108:] - obs[i - 1, 108:]).max() > 1.0), 80)
    replay = LatticeAgent(env.obs_spec, H)
    np.testing.assert_allclose(np.array([replay.act(o) for o in obs[:end]]), labels[:end], atol=1e-5)
    params = DaggerParams(rounds=2, steps=50, samples=500, progress_bar=False)
    rows, X, Y = dagger(actor, obs, labels, env, LatticeAgent(env.obs_spec, H), params, seed=1, eval_seed=2)
    assert [r["dataset"] for r in rows] == [130, 180] and X.shape[0] == Y.shape[0] == 180
    np.testing.assert_array_equal(X[:80], obs)


def test_collect_and_dagger_streams_give_the_same_data_in_one_or_two_processes(tmp_path):
    """`streams: 2`: the data are the two streams' serial rollouts (seeds drawn from the stage's seed)
    concatenated in order, the same whether one or two worker processes ran them."""
    import torch

    from agents.bc import CollectParams, _collect, collect, split_steps
    from agents.dagger import DaggerParams, round_rollout, rollout
    from agents.networks import Actor
    from agents.vector import BatchedVectorEnv
    from envs.path_env import PathPlanningEnv
    from functools import partial

    assert split_steps(7, 3) == [3, 2, 2] and sum(split_steps(90_000, 7)) == 90_000
    exp = _nudge_exp(tmp_path)
    env = PathPlanningEnv(exp.env_config())
    params = CollectParams(steps=61, max_episode_steps=20, expert="lattice", streams=2, progress_bar=False)
    seeds = np.random.default_rng(5).integers(2**63 - 1, size=2)
    parts = [_collect(exp, env, params.model_copy(update={"steps": n}), int(s)) for n, s in zip((31, 30), seeds)]
    torch.manual_seed(0)
    actor = Actor(env.observation_space.shape[0], H)
    dparams = DaggerParams(steps=41, streams=2, progress_bar=False)
    dseeds = np.random.default_rng(9).integers(2**63 - 1, size=2)
    dparts = [rollout(env, actor, LatticeAgent(env.obs_spec, H), n, np.random.default_rng(int(s)), 0.0)
              for n, s in zip((21, 20), dseeds)]
    for workers in (1, 2):
        envs = BatchedVectorEnv([partial(PathPlanningEnv, exp.env_config())] * 2, workers=workers, groups=2)
        try:
            data = collect(exp, env, params, seed=5, stream_envs=envs)
            obs, labels, stats = round_rollout(env, actor, LatticeAgent(env.obs_spec, H), dparams,
                                               np.random.default_rng(9), envs)
        finally:
            envs.close()
        for key in ("obs", "expert", "expert_path", "expert_path_valid"):
            np.testing.assert_array_equal(data[key], np.concatenate([p[key] for p in parts]))
        assert int(data["episodes"]) == sum(int(p["episodes"]) for p in parts) >= 3
        np.testing.assert_array_equal(obs, np.concatenate([p[0] for p in dparts]))
        np.testing.assert_array_equal(labels, np.concatenate([p[1] for p in dparts]))
        assert stats["episodes"] == sum(p[2]["episodes"] for p in dparts)
    with pytest.raises(ValueError, match="streams 2"):
        collect(exp, env, params, seed=5)


def test_collect_bc_dagger_pipeline_with_streams_in_worker_processes(tmp_path):
    """`train.collect.streams` / `train.dagger.streams` through `pwl.run`: the stages run their streams
    in worker processes and write data sets of the asked sizes."""
    from agents.bc import load_dataset
    from pwl.app.pipeline.run import main

    skir = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir"
    exp = tmp_path / "streams.yaml"
    exp.write_text(f"""
name: streams
seed: 4
stages: [collect, bc, dagger]
track: {{map: {skir / 'skir_map.yaml'}, raceline: {skir / 'skir_raceline.csv'}}}
obstacles: {{layout: random, count: 2}}
env: {{predict_time: 2.0, observation: [lidar, horizon_path]}}
train:
  collect: {{steps: 90, expert: lattice, max_episode_steps: 30, streams: 2, progress_bar: false}}
  bc: {{samples: 512, target: expert, eval_every: 512, eval_episodes: 0, progress_bar: false}}
  dagger: {{rounds: 1, steps: 40, samples: 256, streams: 2, progress_bar: false}}
output: {tmp_path / 'out'}
""")
    assert main([str(exp)]) == 0
    demos, _ = load_dataset(tmp_path / "out" / "demos.npz")
    aggregated, _ = load_dataset(tmp_path / "out" / "dagger_demos.npz")
    assert len(demos["obs"]) == 90 and len(aggregated["obs"]) == 130
