"""PPO (agents/ppo.py): GAE by hand, truncation vs termination, learning on a toy task, BC init, vector
envs, the stage and the pipeline. Resume: test_ppo_resume.py; the update: test_ppo_update.py."""
from __future__ import annotations

import logging
import os
import signal
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import agents.ppo as ppo
import agents.rollout as rollout
from agents.networks import Actor
from agents.policy import CheckpointError, load_policy, save_policy
from pwl.app.pipeline.stages import RunContext

from ppo_toys import TIMING, TOY_SPEC, Messages, ReachEnv, mean_return, rows, toy_exp, toy_fns

torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------------ GAE


def test_gae_matches_hand_computed_example():
    gamma, lam = 0.9, 0.8
    r = np.array([[1.0], [2.0], [3.0]])
    v = np.array([[0.5], [1.0], [1.5]])
    no = np.zeros((3, 1), bool)
    adv, ret = rollout.compute_gae(r, v, np.array([2.0]), no, no, ~no, gamma, lam)
    # delta_2 = 3 + .9*2 - 1.5 = 3.3; delta_1 = 2 + .9*1.5 - 1 = 2.35; delta_0 = 1 + .9*1 - .5 = 1.4
    expected = np.array([1.4 + 0.72 * (2.35 + 0.72 * 3.3), 2.35 + 0.72 * 3.3, 3.3])
    np.testing.assert_allclose(adv[:, 0], expected, rtol=1e-12)
    np.testing.assert_allclose(ret, adv + v)


def test_truncation_bootstraps_final_value_termination_does_not():
    """Episode ends at t=1; t=2 is the NEXT_STEP reset step whose obs is s_final (value 1.5)."""
    gamma, lam = 0.9, 0.8
    r = np.array([[1.0], [2.0], [0.0]])
    v = np.array([[0.5], [1.0], [1.5]])
    ended = np.array([[False], [True], [False]])
    valid = np.array([[True], [True], [False]])
    no = np.zeros((3, 1), bool)
    adv_term, _ = rollout.compute_gae(r, v, np.array([7.0]), ended, no, valid, gamma, lam)
    adv_trunc, _ = rollout.compute_gae(r, v, np.array([7.0]), no, ended, valid, gamma, lam)
    np.testing.assert_allclose(adv_term[:, 0], [1.4 + 0.72 * 1.0, 2.0 - 1.0, 0.0])  # V(terminal) = 0
    np.testing.assert_allclose(adv_trunc[:, 0], [1.4 + 0.72 * 2.35, 2.0 + 0.9 * 1.5 - 1.0, 0.0])  # V(s_final)
    # nothing of the next episode (next_value 7) leaks across the boundary
    assert adv_trunc[1, 0] - adv_term[1, 0] == pytest.approx(0.9 * 1.5)


def test_truncation_at_rollout_end_uses_next_value():
    r, v = np.array([[1.0]]), np.array([[0.5]])
    ended, no = np.array([[True]]), np.array([[False]])
    adv_trunc, _ = rollout.compute_gae(r, v, np.array([2.0]), no, ended, ~no, 0.9, 0.8)
    adv_term, _ = rollout.compute_gae(r, v, np.array([2.0]), ended, no, ~no, 0.9, 0.8)
    assert adv_trunc[0, 0] == pytest.approx(1.0 + 0.9 * 2.0 - 0.5)
    assert adv_term[0, 0] == pytest.approx(1.0 - 0.5)


def test_completed_lap_is_bootstrapped_like_a_time_limit_collision_is_terminal():
    term = np.array([True, True, False, False])
    trunc = np.array([False, False, True, False])
    infos = {"lap_completed": np.array([True, False, False, False]), "_lap_completed": np.ones(4, bool)}
    valid = np.ones(4, bool)
    te, tr = rollout.episode_ends(term, trunc, infos, valid)
    assert te.tolist() == [False, True, False, False]  # the collision
    assert tr.tolist() == [True, False, True, False]  # the lap and the time limit
    te, tr = rollout.episode_ends(term, trunc, infos, valid, bootstrap_on_lap=False)
    assert te.tolist() == [True, True, False, False] and tr.tolist() == [False, False, True, False]
    te, tr = rollout.episode_ends(term, trunc, infos, np.array([True, False, True, True]))
    assert te.tolist() == [False, False, False, False]


# ------------------------------------------------------------------------------------------------ learning


def test_ppo_improves_return_on_toy_task(tmp_path):
    exp = toy_exp(tmp_path, total_steps=24_576, num_envs=8, learning_rate=1e-3)
    captured = {}
    ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=toy_fns(8),
              on_update=lambda u, agent: captured.setdefault("first", mean_return(agent.actor)) if u == 1 else None)
    actor, blob = load_policy(tmp_path / "policy.pt", TOY_SPEC)
    assert blob["algo"] == "ppo"
    before, after = captured["first"], mean_return(actor)
    # a still actor scores about -13 (20 steps x mean |p - g|); moving to the goal about -2
    assert after > before + 5.0, (before, after)
    assert after > -5.0, after
    log = rows(tmp_path / "train.csv")
    assert list(log[0])[:12] == ppo.TRAIN_COLUMNS[:12]
    # every logged episode is exactly the 20-step time limit: NEXT_STEP reset steps are not transitions
    lengths = {float(r["episodic_length"]) for r in log if r["episodic_length"]}
    assert lengths == {20.0}
    assert float(log[-1]["global_step"]) >= 24_576
    assert float(log[-1]["episodic_return"]) > float(log[0]["episodic_return"]) + 5.0


# ------------------------------------------------------------------------------------------------ BC init


def bc_like_policy(path: Path, spec: dict = TOY_SPEC) -> Actor:
    """A stand-in for a BC policy: non-trivial outputs and observation statistics."""
    g = torch.Generator().manual_seed(0)
    actor = Actor(2, 1, hidden=64, layers=2)
    with torch.no_grad():
        for q in actor.net.parameters():
            q.copy_(torch.randn(q.shape, generator=g) * 0.3)
    actor.norm.set(np.array([0.1, -0.2]), np.array([0.6, 0.5]))
    save_policy(path, actor, spec, "bc")
    return actor.eval()


def test_bc_initialised_agent_acts_like_bc(tmp_path):
    bc = bc_like_policy(tmp_path / "bc.pt")
    obs = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (32, 2)), dtype=torch.float32)
    params = ppo.PPOParams(log_std_init=-2.0)
    agent, _ = ppo.build_agent(2, 1, params, tmp_path / "bc.pt", TOY_SPEC)
    with torch.no_grad():
        assert torch.equal(agent.actor(obs), bc(obs))
        assert torch.allclose(agent.actor.log_std, torch.tensor([-2.0]))
        assert torch.equal(agent.critic.norm.mean, bc.norm.mean) and torch.equal(agent.critic.norm.std, bc.norm.std)
        # a std floor above BC's stds reparametrises the first layer: same actions, wider normalisation
        floored, _ = ppo.build_agent(2, 1, ppo.PPOParams(obs_std_floor=1.0), tmp_path / "bc.pt", TOY_SPEC)
        assert torch.equal(floored.actor.norm.std, torch.ones(2))
        torch.testing.assert_close(floored.actor(obs), bc(obs), rtol=1e-5, atol=1e-6)
        # so does refitting mean and std (`refit_obs_norm`)
        ppo.renormalise(floored.actor, torch.tensor([0.5, -1.0]), torch.tensor([2.0, 0.25]))
        assert torch.equal(floored.actor.norm.mean, torch.tensor([0.5, -1.0]))
        torch.testing.assert_close(floored.actor(obs), bc(obs), rtol=1e-5, atol=1e-5)

    # with a critic warm-up, the first update moves only the critic: the first actions are BC's
    out = tmp_path / "run"
    exp = toy_exp(out, init=tmp_path / "bc.pt", total_steps=400, critic_warmup=1)  # one update
    seen = {}
    ppo.train(exp, RunContext(out_dir=out), env_fns=toy_fns(4),
              on_update=lambda u, a: seen.setdefault(u, a.actor(obs).detach().clone()))
    assert torch.equal(seen[1], bc(obs))
    trained, blob = load_policy(out / "policy.pt", TOY_SPEC)
    assert blob["init"] == str(tmp_path / "bc.pt")
    with torch.no_grad():
        assert torch.equal(trained(obs), bc(obs))


def test_bc_init_from_earlier_stage_checkpoint(tmp_path):
    """`ctx.checkpoint` (the bc stage's policy.pt in the same folder) is used and kept as bc_policy.pt."""
    bc = bc_like_policy(tmp_path / "policy.pt")
    (tmp_path / "train.csv").write_text("samples,loss\n1000,0.5\n")  # what the bc stage logged
    exp = toy_exp(tmp_path, total_steps=512, critic_warmup=1)
    ctx = RunContext(out_dir=tmp_path, checkpoint=tmp_path / "policy.pt")
    ppo.train(exp, ctx, env_fns=toy_fns(4))
    kept, _ = load_policy(tmp_path / "bc_policy.pt", TOY_SPEC)
    obs = torch.zeros((4, 2))
    with torch.no_grad():
        assert torch.equal(kept(obs), bc(obs))
    assert load_policy(tmp_path / "policy.pt", TOY_SPEC)[1]["algo"] == "ppo"
    assert (tmp_path / "bc_train.csv").read_text().startswith("samples,loss")
    assert list(rows(tmp_path / "train.csv")[0])[:1] == ["global_step"]


def test_async_vector_env_runs_and_logs(tmp_path):
    exp = toy_exp(tmp_path, total_steps=256, num_envs=2, num_steps=128, vector="async")
    ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=toy_fns(2))
    log = rows(tmp_path / "train.csv")
    assert len(log) == 2 and {float(r["episodic_length"]) for r in log} == {20.0}


def test_batched_vector_env_gives_the_sync_run_exactly(tmp_path):
    """2 worker processes x 2 envs in shared memory, critic pass in a thread: the same train.csv as sync."""
    logs = {}
    for vector in ("sync", "batched"):
        exp = toy_exp(tmp_path / vector, total_steps=1024, vector=vector, workers=2)
        ppo.train(exp, RunContext(out_dir=tmp_path / vector), env_fns=toy_fns(4))
        logs[vector] = [{k: v for k, v in r.items() if k not in TIMING} for r in rows(tmp_path / vector / "train.csv")]
    assert len(logs["sync"]) == 3 and logs["batched"] == logs["sync"]


class JitterReachEnv(ReachEnv):
    """ReachEnv whose time limit is drawn per episode (10-30 steps) and whose steps take a random,
    unseeded 0-1 ms: groups of envs finish their steps in a different order on every run."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.time_limit = int(self.np_random.integers(10, 31))
        return obs, info

    def step(self, action):
        import time
        time.sleep(os.urandom(1)[0] / 255e3)
        return super().step(action)


def test_groups_rolled_out_in_their_workers_give_the_lockstep_run_exactly(tmp_path):
    """4 groups of envs in 2 workers (2 groups each) or 1, each group's rollout run in its worker,
    with random per-step delays: train.csv is that of the sync (lockstep, in-process) run."""
    logs = {}
    for name, vector, workers in (("sync", "sync", None), ("w2", "batched", 2), ("w1", "batched", 1)):
        exp = toy_exp(tmp_path / name, total_steps=512, num_steps=64, vector=vector, workers=workers, groups=4)
        ppo.train(exp, RunContext(out_dir=tmp_path / name), env_fns=[JitterReachEnv for _ in range(4)])
        logs[name] = [{k: v for k, v in r.items() if k not in TIMING} for r in rows(tmp_path / name / "train.csv")]
    assert len(logs["sync"]) >= 2 and int(logs["sync"][-1]["episodes"]) > 0
    assert logs["w2"] == logs["sync"] and logs["w1"] == logs["sync"]


def _steps_of(envs, stop, actions):
    """map_groups' function: the step results of a group's envs under `actions` (T, n, 1), copied
    (a worker's SyncVectorEnv returns its own observation buffer)."""
    return [tuple(np.copy(x) for x in envs.step(a)[:4]) for a in actions]


def _fail_in_group(envs, stop, group):
    if group == 0:
        raise ZeroDivisionError("group 0")
    return group


def _until_stopped(envs, stop):
    import time
    t0 = time.perf_counter()
    while not stop() and time.perf_counter() - t0 < 30:
        time.sleep(0.005)
    return stop()


def test_map_groups_runs_each_groups_function_in_its_worker():
    """map_groups = the same function on each group's own SyncVectorEnv in this process; abort() stops
    a running function; a failing group is raised after every worker answered."""
    import threading

    from agents.vector import BatchedVectorEnv, SyncVectorEnv, env_groups

    assert env_groups(5, 2) == [(0, 2), (2, 5)] and env_groups(2, 4) == [(0, 1), (1, 2)]
    batched = BatchedVectorEnv(toy_fns(5), workers=2, groups=3)
    sync = [SyncVectorEnv(toy_fns(hi - lo)) for lo, hi in batched.groups]
    try:
        assert batched.groups == [(0, 2), (2, 3), (3, 5)] and batched.num_workers == 2
        batched.reset(seed=4)
        for s, (lo, _) in zip(sync, batched.groups):
            s.reset(seed=4 + lo)
        acts = np.random.default_rng(0).uniform(-1, 1, (25, 5, 1)).astype(np.float32)
        got = batched.map_groups(_steps_of, [(acts[:, lo:hi],) for lo, hi in batched.groups])
        want = [_steps_of(s, None, acts[:, lo:hi]) for s, (lo, hi) in zip(sync, batched.groups)]
        for g_got, g_want in zip(got, want):
            for x, y in zip(g_got, g_want):
                for a, b in zip(x, y):
                    np.testing.assert_array_equal(a, b)
        threading.Timer(0.3, batched.abort).start()
        assert batched.map_groups(_until_stopped, [()] * 3) == [True] * 3
        assert batched.map_groups(_fail_in_group, [(g + 1,) for g in range(3)]) == [1, 2, 3]  # unaborted again
        assert batched.get_attr("time_limit") == (20,) * 5
        with pytest.raises(RuntimeError, match="ZeroDivisionError: group 0"):
            batched.map_groups(_fail_in_group, [(g,) for g in range(3)])
        with pytest.raises(RuntimeError, match="unusable after a worker failed"):  # it has exited
            batched.get_attr("time_limit")
    finally:
        batched.close()
        for s in sync:
            s.close()


def test_batched_vector_env_infos_and_attributes():
    from agents.vector import BatchedVectorEnv, merge_infos

    envs = BatchedVectorEnv(toy_fns(3), workers=2)
    try:
        obs, _ = envs.reset(seed=7)
        ref = gym.vector.SyncVectorEnv(toy_fns(3))
        np.testing.assert_array_equal(obs, ref.reset(seed=7)[0])
        assert envs.get_attr("time_limit") == (20, 20, 20)
        envs.set_attr("time_limit", [1, 2, 3])
        ref.set_attr("time_limit", [1, 2, 3])
        for _ in range(3):
            a = np.full((3, 1), 0.5, np.float32)
            got, want = envs.step(a), ref.step(a)
            for x, y in zip(got[:4], want[:4]):
                np.testing.assert_array_equal(x, y)
            assert got[4].keys() == want[4].keys()
            for key in want[4]:
                if isinstance(want[4][key], dict):
                    for k in want[4][key]:
                        np.testing.assert_array_equal(got[4][key][k], want[4][key][k])
                else:
                    np.testing.assert_array_equal(got[4][key], want[4][key])
    finally:
        envs.close()
    merged = merge_infos([{"a": np.array([1, 2]), "_a": np.array([True, True])}, {}], [2, 1])
    assert merged["a"].tolist() == [1, 2, 0] and merged["_a"].tolist() == [True, True, False]


def test_tensorboard_log_has_cleanrl_scalar_names(tmp_path):
    pytest.importorskip("tensorboard", reason="tensorboard is the optional [tensorboard] extra")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    exp = toy_exp(tmp_path, total_steps=512, log=["csv", "tensorboard"])
    ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=toy_fns(4))
    acc = EventAccumulator(str(tmp_path / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"charts/episodic_return", "charts/SPS", "losses/value_loss", "losses/policy_loss", "losses/entropy",
            "losses/approx_kl", "charts/learning_rate"} <= tags
    csv_rows = rows(tmp_path / "train.csv")
    values = [e.value for e in acc.Scalars("losses/value_loss")]
    assert [e.step for e in acc.Scalars("losses/value_loss")] == [int(r["global_step"]) for r in csv_rows]
    np.testing.assert_allclose(values, [float(r["value_loss"]) for r in csv_rows], rtol=1e-6)


def test_tensorboard_asked_but_missing_is_a_one_line_config_error(tmp_path, monkeypatch):
    import importlib.util

    from pwl.app.pipeline.config import ConfigError

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ConfigError, match=r"train\.ppo\.log: .*tensorboard is not installed"):
        toy_exp(tmp_path, log=["csv", "tensorboard"])
    with pytest.raises(ConfigError, match="unknown log backend 'wandb'"):
        toy_exp(tmp_path, log=["csv", "wandb"])


def test_obs_spec_mismatch_is_a_clear_error(tmp_path):
    bc_like_policy(tmp_path / "bc.pt", {**TOY_SPEC, "horizon": 5})
    exp = toy_exp(tmp_path / "run", init=tmp_path / "bc.pt")
    with pytest.raises(CheckpointError, match="horizon: trained 5, env 1"):
        ppo.train(exp, RunContext(out_dir=tmp_path / "run"), env_fns=toy_fns(4))


# ------------------------------------------------------------------------------------------------ stage


def test_ppo_stage_on_the_real_env_then_eval(tmp_path):
    """`stages: [ppo, eval]` through the runner: the eval stage loads the PPO policy."""
    from pwl.app.pipeline.run import main

    exp = tmp_path / "tiny.yaml"
    skir = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir"
    exp.write_text(f"""
name: tiny
seed: 1
stages: [ppo, eval]
track: {{map: {skir / 'skir_map.yaml'}, raceline: {skir / 'skir_raceline.csv'}}}
obstacles: {{layout: 2obs}}
env: {{predict_time: 2.0, reward: {{offset_l1: 1.0}}}}
agent: {{name: ppo}}
train:
  ppo: {{total_steps: 256, num_envs: 2, num_steps: 64, update_epochs: 1, num_minibatches: 2, hidden: 32,
         layers: 1, obs_norm_steps: 64, progress_bar: false}}
eval: {{episodes: 1, video: false, progress_bar: false}}
output: {tmp_path / 'out'}
""")
    assert main([str(exp)]) == 0
    log = rows(tmp_path / "out" / "train.csv")
    assert len(log) == 2 and int(log[-1]["global_step"]) > 64 + 200
    assert (tmp_path / "out" / "episodes.csv").is_file()
    assert load_policy(tmp_path / "out" / "policy.pt")[1]["algo"] == "ppo"


def test_shipped_nudge_experiments_validate_in_a_fresh_interpreter():
    """`python -m pwl.run nudge_*.yaml` must know stage `ppo` without anyone importing agents.ppo first."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    files = sorted((root / "assets" / "experiments").glob("nudge_*.yaml"))
    assert len(files) >= 5
    code = ("import sys; from pwl.app.pipeline.config import load_experiment\n"
            "for f in sys.argv[1:]: load_experiment(f)")
    proc = subprocess.run([sys.executable, "-c", code, *map(str, files)], capture_output=True, text=True,
                          cwd=root, timeout=120)
    assert proc.returncode == 0, proc.stderr.strip().splitlines()[-1]


# ------------------------------------------------------------------------------------------------ pipeline


def pipeline_yaml(tmp_path: Path, stages: str = "[collect, bc, ppo, eval]") -> Path:
    skir = Path(__file__).resolve().parent.parent / "assets" / "tracks" / "skir"
    exp = tmp_path / "pipe.yaml"
    exp.write_text(f"""
name: pipe
seed: 2
stages: {stages}
track: {{map: {skir / 'skir_map.yaml'}, raceline: {skir / 'skir_raceline.csv'}}}
obstacles: {{layout: 2obs}}
env: {{predict_time: 2.0}}
agent: {{name: ppo}}
train:
  collect: {{steps: 200, progress_bar: false}}
  bc: {{samples: 2000, eval_every: 1000, eval_episodes: 0, progress_bar: false}}
  ppo: {{total_steps: 480, num_envs: 2, num_steps: 64, update_epochs: 1, num_minibatches: 2, checkpoint_every: 1,
         progress_bar: false, vector: sync}}
eval: {{episodes: 1, video: false, progress_bar: false}}
output: {tmp_path / 'out'}
""")
    return exp


def test_resumed_pipeline_skips_complete_stages_and_keeps_ppo_policy(tmp_path, monkeypatch):
    """collect -> bc -> ppo interrupted at update 2; `--set train.ppo.resume=true` skips collect and bc,
    continues PPO (train.csv contiguous) and never puts a BC policy in policy.pt."""
    import pwl.app.pipeline.stages as stages
    from pwl.app.pipeline.run import main

    exp, out = pipeline_yaml(tmp_path), tmp_path / "out"
    real_train = stages.train

    def interrupted(*args, **kwargs):
        def ctrl_c_at_2(update, agent):
            if update == 2:
                os.kill(os.getpid(), signal.SIGINT)
        return real_train(*args, **kwargs, on_update=ctrl_c_at_2)

    monkeypatch.setattr(stages, "train", interrupted)
    assert main([str(exp)]) == 130
    assert load_policy(out / "bc_policy.pt")[1]["algo"] == "bc"
    assert (out / "bc_train.csv").read_text().startswith("samples,")
    assert load_policy(out / "policy.pt")[1]["algo"] == "ppo"
    assert [int(r["update"]) for r in rows(out / "train.csv")] == [1, 2]
    kept = {name: (out / name).read_bytes() for name in ("demos.npz", "bc_policy.pt", "bc_train.csv")}

    monkeypatch.setattr(stages, "train", real_train)
    caplog = Messages()
    logging.getLogger("pwl").addHandler(caplog)
    try:
        assert main([str(exp), "--set", "train.ppo.resume=true"]) == 0
    finally:
        logging.getLogger("pwl").removeHandler(caplog)
    assert "stage collect: outputs complete" in caplog.text and "stage bc: outputs complete" in caplog.text
    assert "ppo: resumed at update 2" in caplog.text
    assert {name: (out / name).read_bytes() for name in kept} == kept  # collect and bc did not run again
    log = rows(out / "train.csv")
    assert [int(r["update"]) for r in log] == list(range(1, len(log) + 1)) and int(log[-1]["global_step"]) >= 480
    policy = load_policy(out / "policy.pt")[1]
    assert policy["algo"] == "ppo" and policy["init"] == str(out / "bc_policy.pt")
    assert (out / "episodes.csv").is_file()

    caplog.text = ""
    logging.getLogger("pwl").addHandler(caplog)
    try:  # finished: ppo is complete too, eval runs again
        assert main([str(exp), "--set", "train.ppo.resume=true"]) == 0
    finally:
        logging.getLogger("pwl").removeHandler(caplog)
    assert "stage ppo: outputs complete" in caplog.text and "stage eval done" in caplog.text
    assert rows(out / "train.csv") == log


def test_bc_only_run_leaves_a_loadable_policy_pt(tmp_path):
    from pwl.app.pipeline.run import main

    exp, out = pipeline_yaml(tmp_path, "[collect, bc, eval]"), tmp_path / "out"
    assert main([str(exp)]) == 0
    assert load_policy(out / "policy.pt")[1]["algo"] == "bc"
    assert (out / "policy.pt").read_bytes() == (out / "bc_policy.pt").read_bytes()
    assert (out / "train.csv").read_text() == (out / "bc_train.csv").read_text()
    assert (out / "episodes.csv").is_file()


def test_stage_params_and_outputs_come_from_the_stage_type():
    from pwl.app.pipeline.stages import STAGES, Stage
    from pwl.core import registry

    for name, stage in STAGES.items():
        assert isinstance(registry.get("stage", name), Stage)
        assert registry.params_model("stage", name) is stage.params
    assert registry.params_model("stage", "ppo") is ppo.PPOParams
    assert STAGES["bc"].outputs == ("bc_policy.pt", "bc_train.csv") and STAGES["ppo"].produces == {"checkpoint": "policy.pt"}
    assert not set(STAGES["bc"].outputs) & set(STAGES["ppo"].outputs)  # no stage overwrites another's files


