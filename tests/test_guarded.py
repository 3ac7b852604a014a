"""`agent: guarded` (agents/guarded.py): the student's plan where its simulated car clears the boxes, the
lattice's where it would not; its counters in episodes.csv."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from agents.guarded import GuardedAgent
from agents.networks import Actor
from agents.policy import save_policy
from envs.path_env import PathPlanningEnv
from pwl.app.pipeline.run import main as run_main
from pwl.core.paths import SKIR

NUDGE = {"env": {"predict_time": 2.0, "observation": ["lidar", "horizon_path"]},
         "obstacles": {"layout": "random", "count": 3}}


def raceline_student(path, spec) -> None:
    """A student that always plans the raceline itself (zero offsets): it drives into every box on it."""
    actor = Actor(spec["obs_dim"], spec["horizon"])
    with torch.no_grad():
        for p in list(actor.net.parameters())[-2:]:
            p.zero_()
    save_policy(path, actor, spec, "bc")


def drive(env, agent, seed):
    obs, _ = env.reset(seed=seed)
    agent.reset()
    actions = []
    while True:
        a = agent.act(obs)
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            return info["episode_stats"], np.array(actions)


def test_the_lattice_takes_over_where_the_student_would_hit_a_box(tmp_path):
    env = PathPlanningEnv(NUDGE)
    raceline_student(tmp_path / "zero.pt", env.obs_spec)
    guarded = GuardedAgent(env.obs_spec, 10, checkpoint=tmp_path / "zero.pt")
    for seed in (11, 12, 13):
        plain, _ = drive(env, guarded.student, seed)
        assert plain["collided"]  # the student alone hits a box
        stats, actions = drive(env, guarded, seed)
        assert stats["lap_completed"] and not stats["collided"]
        s = guarded.stats
        assert s["steps"] == len(actions) and 0 < s["fallbacks"] <= s["monitored"] < s["steps"]
        # where the student planned, the action is its plan: zero offsets
        student_steps = (np.abs(actions).max(axis=1) == 0.0).sum()
        assert student_steps >= s["steps"] - s["fallbacks"]


def test_without_boxes_it_is_the_student_bit_for_bit(tmp_path):
    env = PathPlanningEnv({**NUDGE, "obstacles": {"layout": "none"}})
    torch.manual_seed(0)
    save_policy(tmp_path / "p.pt", Actor(env.obs_spec["obs_dim"], 10, out_std=0.05), env.obs_spec, "bc")
    guarded = GuardedAgent(env.obs_spec, 10, checkpoint=tmp_path / "p.pt")
    _, a = drive(env, guarded, 3)
    _, b = drive(env, guarded.student, 3)
    np.testing.assert_array_equal(a, b)
    # short wall fragments (the divider's tip) read as obstacles on a few steps: monitored, never handed over
    assert guarded.stats["fallbacks"] == 0 and guarded.stats["monitored"] < 0.1 * guarded.stats["steps"]


@pytest.mark.usefixtures("fresh_log_handler")
def test_its_counters_are_in_episodes_csv(tmp_path):
    env = PathPlanningEnv(NUDGE)
    raceline_student(tmp_path / "zero.pt", env.obs_spec)
    exp = {"name": "guarded", "seed": 0, "stages": ["eval"], "output": str(tmp_path / "run"),
           "track": {"map": str(SKIR / "skir_map.yaml"), "raceline": str(SKIR / "skir_raceline.csv")},
           **NUDGE, "agent": {"name": "guarded", "checkpoint": str(tmp_path / "zero.pt")},
           "eval": {"episodes": 2, "video": False, "progress_bar": False}}
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump(exp))
    assert run_main([str(tmp_path / "exp.yaml")]) == 0
    table = pd.read_csv(tmp_path / "run" / "episodes.csv")
    assert {"agent_steps", "agent_fallbacks", "agent_monitored"} <= set(table.columns)
    assert (table["agent_fallbacks"] > 0).all() and (table["agent_steps"] == table["steps"]).all()


def test_the_bench_reports_the_guarded_cost(tmp_path, capsys):
    from pwl.app.bench.bench import main as bench_main

    env = PathPlanningEnv(NUDGE)
    raceline_student(tmp_path / "zero.pt", env.obs_spec)
    assert bench_main(["--student", str(tmp_path / "zero.pt"), "--json", "--quick"]) == 0
    import json

    out = json.loads(capsys.readouterr().out)
    assert {"lattice_plan_us", "lattice_closed_loop_plan_us", "student_act_us", "guarded_act_us"} <= set(out)
    assert 0 < out["guarded_fallback_share"] < 1  # the raceline student is handed over near the boxes only
    assert bench_main(["--student", str(tmp_path / "missing.pt")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
