"""`train.ppo.snapshot_every` and `train.ppo.select` (pwl/app/pipeline/select.py): the PPO stage keeps its actor
every N steps and at the end, and policy.pt becomes the snapshot that laps its validation episodes best."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest

from agents.ppo import PPOParams
from pwl.app.pipeline.select import best, score

SKIR = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir"


def tiny_yaml(tmp_path: Path, ppo_extra: str) -> Path:
    exp = tmp_path / "tiny.yaml"
    exp.write_text(f"""
name: tiny
seed: 1
stages: [ppo]
track: {{map: {SKIR / 'skir_map.yaml'}, raceline: {SKIR / 'skir_raceline.csv'}}}
obstacles: {{layout: random, count: 2}}
env: {{predict_time: 2.0, reward: {{offset_l1: 1.0}}}}
agent: {{name: ppo}}
train:
  ppo: {{total_steps: 400, num_envs: 2, num_steps: 64, update_epochs: 1, num_minibatches: 2, hidden: 16,
         layers: 1, obs_norm_steps: 64, progress_bar: false, log_std_init: -1.0{ppo_extra}}}
eval: {{episodes: 1, video: false, progress_bar: false}}
output: {tmp_path / 'out'}
""")
    return exp


def test_the_pick_is_most_laps_then_the_faster_then_the_later():
    rows = [{"laps": 3, "lap_time_s": 16.0}, {"laps": 4, "lap_time_s": 16.5}, {"laps": 4, "lap_time_s": 16.2},
            {"laps": 4, "lap_time_s": 16.2}, {"laps": 0, "lap_time_s": math.nan}]
    assert best(rows) == 3
    assert best([{"laps": 0, "lap_time_s": math.nan}, {"laps": 0, "lap_time_s": math.nan}]) == 1
    got = score([{"lap_completed": True, "collided": False, "lap_time_s": 10.0},
                 {"lap_completed": False, "collided": True, "lap_time_s": math.nan},
                 {"lap_completed": True, "collided": False, "lap_time_s": 12.0}])
    assert got == {"episodes": 3, "laps": 2, "collisions": 1, "lap_time_s": 11.0}


def test_select_without_snapshots_is_refused():
    with pytest.raises(ValueError, match="snapshot_every"):
        PPOParams(select={"episodes": 4})
    assert PPOParams().select is None and PPOParams().snapshot_every == 0


def test_snapshots_then_the_validated_pick_becomes_policy_pt(tmp_path):
    from pwl.app.pipeline.config import load_experiment
    from pwl.app.pipeline.evaluate import build_agent, run_episode
    from pwl.app.pipeline.run import main
    from pwl.app.pipeline.stages import RunContext

    exp_file = tiny_yaml(tmp_path, ", snapshot_every: 128, select: {episodes: 3, seed: 4242}")
    assert main([str(exp_file)]) == 0
    out = tmp_path / "out"
    snaps = sorted((out / "snapshots").glob("policy_*.pt"))
    steps = [int(p.stem.split("_")[1]) for p in snaps]
    with open(out / "train.csv") as f:
        logged = [int(r["global_step"]) for r in csv.DictReader(f)]
    # a snapshot at each update that crossed a multiple of 128 planning steps, and at the last
    crossed = [b for a, b in zip(logged, logged[1:]) if b // 128 > a // 128]
    assert steps[-1] == logged[-1] >= 300 and set(crossed) <= set(steps) <= set(logged) and len(steps) >= 3
    with open(out / "selection.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["snapshot"] for r in rows] == [p.name for p in snaps]
    assert sum(r["chosen"] == "True" for r in rows) == 1
    chosen = next(i for i, r in enumerate(rows) if r["chosen"] == "True")
    assert (out / "policy.pt").read_bytes() == snaps[chosen].read_bytes()
    # every snapshot's figures again, independently: the same validation episodes driven one by one
    exp = load_experiment(exp_file).for_eval()
    env = RunContext(out).make_env(exp)
    again = []
    for path in snaps:
        agent = build_agent(exp, env, path)
        stats = [run_episode(env, agent, 4242 + k)[0] for k in range(3)]
        again.append(sum(bool(s["lap_completed"]) for s in stats))
    assert again == [int(r["laps"]) for r in rows]
    assert again[chosen] == max(again)
    # the stage is complete: a resumed run skips it (nothing re-validated, policy.pt kept)
    before = (out / "selection.csv").stat().st_mtime_ns
    assert main([str(exp_file), "--set", "train.ppo.resume=true"]) == 0
    assert (out / "selection.csv").stat().st_mtime_ns == before
    # a fresh run into the same folder chooses among its own snapshots only
    (out / "snapshots" / "policy_999999999.pt").write_bytes(snaps[0].read_bytes())
    assert main([str(exp_file), "--set", "train.ppo.total_steps=200"]) == 0
    with open(out / "selection.csv") as f:
        assert [r["snapshot"] for r in csv.DictReader(f)] == [p.name for p in sorted((out / "snapshots").glob("*.pt"))]
    assert not (out / "snapshots" / "policy_999999999.pt").exists()


def test_without_select_no_snapshots_are_written(tmp_path):
    from pwl.app.pipeline.run import main

    assert main([str(tiny_yaml(tmp_path, ""))]) == 0
    assert not (tmp_path / "out" / "snapshots").exists()
    assert not (tmp_path / "out" / "selection.csv").exists()


def test_obstacles_count_sets_the_training_envs_boxes_only(tmp_path, monkeypatch):
    """train.ppo.obstacles_count: the PPO envs draw that many boxes (4 here, against the experiment's 2);
    the experiment's own count stays for eval; without it the experiment is unchanged (the same object)."""
    from envs.path_env import PathPlanningEnv
    from pwl.app.pipeline import stages
    from pwl.app.pipeline.config import load_experiment
    from pwl.app.pipeline.run import main

    built = []

    def spy(config, *args, **kwargs):
        built.append(config)
        return real(config, *args, **kwargs)

    real = stages.build_worker_env
    monkeypatch.setattr(stages, "build_worker_env", spy)
    exp_file = tiny_yaml(tmp_path, ", obstacles_count: 4, vector: sync")
    assert main([str(exp_file)]) == 0
    assert built and {c.obstacles.count for c in built} == {4}
    env = PathPlanningEnv(built[0])
    assert all(len(env.reset(seed=s)[1]["obstacles"]) == 4 for s in range(3))
    exp = load_experiment(exp_file)
    assert exp.obstacles.count == 2 and exp.for_eval().obstacles.count == 2
    assert exp.with_obstacles_count(None) is exp
    assert exp.with_obstacles_count([3, 4]).obstacles.count == [3, 4]


@pytest.mark.parametrize("extra, expect", [
    (", obstacles_count: -1", "train.ppo.obstacles_count -1"),
    (", obstacles_count: {choices: []}", "train.ppo.obstacles_count"),
])
def test_bad_obstacles_count_is_refused_in_one_line(tmp_path, capsys, extra, expect):
    from pwl.app.pipeline.run import main

    assert main([str(tiny_yaml(tmp_path, extra))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not (tmp_path / "out").exists()


def test_obstacles_count_needs_random_layouts(tmp_path, capsys):
    from pwl.app.pipeline.run import main

    path = tiny_yaml(tmp_path, ", obstacles_count: 3")
    path.write_text(path.read_text().replace("obstacles: {layout: random, count: 2}", "obstacles: {layout: none}"))
    assert main([str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs obstacles.layout: random" in err[0], err
