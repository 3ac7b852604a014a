"""PPO resume (agents/ppo.py, agents/rollout.py): after checkpoints, Ctrl-C, crashes and SIGKILL, the
episode journals replay and the resumed run gives the uninterrupted run's files."""
from __future__ import annotations

import logging
import os
import shutil
import signal
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

import agents.ppo as ppo
import agents.rollout as rollout
from agents.policy import CheckpointError, load_policy
from pwl.app.pipeline.stages import RunContext

from ppo_toys import TIMING, TOY_SPEC, Messages, ReachEnv, rows, toy_exp, toy_fns

torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------------ resume


def test_interrupted_then_resumed_run_is_contiguous(tmp_path):
    exp = toy_exp(tmp_path, total_steps=6 * 480)  # 512 steps per rollout, 488 of them transitions
    at_stop = {}

    def ctrl_c_at_3(update, agent):
        if update == 3:
            at_stop.update({k: v.clone() for k, v in agent.actor.state_dict().items()})
            os.kill(os.getpid(), signal.SIGINT)  # the real Ctrl-C path: handler, then checkpoint

    with pytest.raises(KeyboardInterrupt):
        ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=toy_fns(4), on_update=ctrl_c_at_3)
    assert [int(r["update"]) for r in rows(tmp_path / "train.csv")] == [1, 2, 3]
    blob = ppo.load_checkpoint(tmp_path / ppo.CHECKPOINT_NAME)
    assert blob["update"] == 3 and blob["global_step"] == int(rows(tmp_path / "train.csv")[-1]["global_step"])
    for k, v in at_stop.items():
        assert torch.equal(blob["actor"][k], v), k
    actor, _ = load_policy(tmp_path / "policy.pt", TOY_SPEC)
    for k, v in at_stop.items():
        assert torch.equal(actor.state_dict()[k], v), k

    # crash (no checkpoint) after update 5: rows 4, 5 are written but the checkpoint is at 4
    def crash_at_5(update, agent):
        if update == 5:
            raise RuntimeError("crash")

    resumed = toy_exp(tmp_path, total_steps=6 * 480, resume=True)
    resumed_first = {}

    def check_first(update, agent):
        resumed_first.setdefault(update, True)
        crash_at_5(update, agent)

    with pytest.raises(RuntimeError):
        ppo.train(resumed, RunContext(out_dir=tmp_path), env_fns=toy_fns(4), on_update=check_first)
    assert min(resumed_first) == 4  # continued after the checkpoint, not from scratch
    assert [int(r["update"]) for r in rows(tmp_path / "train.csv")] == [1, 2, 3, 4, 5]
    assert ppo.load_checkpoint(tmp_path / ppo.CHECKPOINT_NAME)["update"] == 4

    ppo.train(resumed, RunContext(out_dir=tmp_path), env_fns=toy_fns(4))
    log = rows(tmp_path / "train.csv")
    assert [int(r["update"]) for r in log] == [1, 2, 3, 4, 5, 6]  # row 5 of the crash replaced, none missing
    steps = np.diff([0] + [int(r["global_step"]) for r in log])
    # each update adds its rollout's real transitions (512 minus the NEXT_STEP reset steps)
    assert np.all((steps > 512 * 19 / 21 - 8) & (steps <= 512)), steps
    assert ppo.load_checkpoint(tmp_path / ppo.CHECKPOINT_NAME)["update"] == 6


class NoisyReachEnv(ReachEnv):
    """ReachEnv whose time limit is drawn per episode (5-40 steps) and whose steps add noise drawn
    from np_random: episodes of many lengths run across rollouts and checkpoints, and the steps use
    the env's generator too. `press`: a file; the first env step that finds it missing after
    `press_at` steps of this env creates it and presses Ctrl-C in the trainer's process (once per
    test, whichever process the env lives in)."""

    def __init__(self, press: str | None = None, press_at: int = 0):
        super().__init__()
        self.press, self.press_at, self.count = press, press_at, 0

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.time_limit = int(self.np_random.integers(5, 41))
        return obs, info

    def step(self, action):
        self.count += 1
        if self.press and self.count >= self.press_at and not os.path.exists(self.press):
            Path(self.press).touch()
            in_worker = __import__("multiprocessing").parent_process() is not None  # a batched worker ignores it
            os.kill(os.getppid() if in_worker else os.getpid(), signal.SIGINT)
        self.p += 0.05 * float(self.np_random.normal())
        return super().step(action)


RESUME = dict(total_steps=8 * 45, num_envs=3, num_steps=16, num_minibatches=2, update_epochs=2, hidden=16,
              layers=1, obs_norm_steps=20, checkpoint_every=1, vector="sync")


def noisy_fns(n: int, press: Path | None = None, press_at: int = 0) -> list:
    return [partial(NoisyReachEnv, str(press) if press and i == 0 else None, press_at) for i in range(n)]


def exact(value):
    """`value` with every tensor as (dtype, shape, bytes) and NaN as a string: == is bit for bit."""
    if isinstance(value, dict):
        return {k: exact(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [exact(v) for v in value]
    if isinstance(value, torch.Tensor):
        return str(value.dtype), tuple(value.shape), value.contiguous().numpy().tobytes()
    return "nan" if isinstance(value, float) and value != value else value


def run_outputs(out: Path) -> dict:
    """What a finished run leaves, to compare: policy.pt's bytes, train.csv without its timing
    columns, and every entry of the final checkpoint bit for bit but wall time, timing columns and
    `params` (train.ppo as run: resume true in a resumed run)."""
    blob = ppo.load_checkpoint(out / ppo.CHECKPOINT_NAME)
    blob.pop("wall_time_s")
    blob.pop("params")
    blob["rows"] = [{k: v for k, v in r.items() if k not in TIMING} for r in blob["rows"]]
    return {"policy.pt": (out / "policy.pt").read_bytes(), "checkpoint": exact(blob),
            "train.csv": [{k: v for k, v in r.items() if k not in TIMING} for r in rows(out / "train.csv")]}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> tuple[Path, dict]:
    """The reference: the run of `RESUME` in one go (its folder is emptied for the interrupted runs)."""
    out = tmp_path_factory.mktemp("resume") / "run"
    ppo.train(toy_exp(out, **RESUME), RunContext(out_dir=out), env_fns=noisy_fns(3))
    want = run_outputs(out)
    assert len(want["train.csv"]) >= 7 and sum(int(r["episodes"]) for r in want["train.csv"]) >= 10
    shutil.rmtree(out)
    return out, want


def _ctrl_c_after(n):
    def on_update(update, agent):
        if update == n:
            os.kill(os.getpid(), signal.SIGINT)  # the real Ctrl-C path: handler, checkpoint, KeyboardInterrupt
    return on_update


def _crash_at(n):
    def on_update(update, agent):
        if update == n:
            raise RuntimeError("crash")  # no checkpoint of this update; its train.csv row is written
    return on_update


@pytest.mark.parametrize("stops, resume_in", [
    ([("ctrl-c after update", 2), ("crash at update", 5)], "sync"),  # stopped twice: the second resume replays a replay
    ([("ctrl-c mid-rollout", 7 + 3 * 16 + 5)], "sync"),  # step 5 of rollout 4 (after the ObsNorm fit's 7): discarded
    ([("crash at update", 7)], "sync"),
    ([("ctrl-c mid-rollout", 7 + 2 * 16 + 5)], "batched"),  # continued in 2 batched workers
])
def test_resumed_run_is_the_uninterrupted_run_byte_for_byte(uninterrupted, stops, resume_in):
    """Stopped (Ctrl-C after an update or mid-rollout, or a crash) and resumed with train.ppo.resume,
    a run ends with the uninterrupted run's policy.pt, train.csv (but for timing columns) and final
    checkpoint: the episodes in progress are replayed from the checkpoint's journal and the RNG
    streams continue where they were. The numbers do not depend on `vector`, so a run continued in
    batched workers (its params given directly: policy.pt records the experiment, which says sync)
    ends the same too."""
    out, want = uninterrupted
    shutil.rmtree(out, ignore_errors=True)
    press = out.parent / f"pressed-{len(stops)}-{stops[0][1]}-{resume_in}"
    press.unlink(missing_ok=True)
    for i, (how, at) in enumerate(stops):
        exp = toy_exp(out, **RESUME, resume=i > 0)
        if how == "ctrl-c mid-rollout":
            with pytest.raises(KeyboardInterrupt):
                ppo.train(exp, RunContext(out_dir=out), env_fns=noisy_fns(3, press, at))
            assert press.exists()
            expect_update = (at - 7) // 16
        else:
            stop = _ctrl_c_after(at) if how == "ctrl-c after update" else _crash_at(at)
            with pytest.raises(KeyboardInterrupt if how.startswith("ctrl-c") else RuntimeError):
                ppo.train(exp, RunContext(out_dir=out), env_fns=noisy_fns(3), on_update=stop)
            expect_update = at if how.startswith("ctrl-c") else at - 1
        blob = ppo.load_checkpoint(out / ppo.CHECKPOINT_NAME)
        assert blob["update"] == expect_update
        assert any(len(e["actions"]) > 0 for e in blob["episodes"])  # episodes were in progress: replayed
    exp = toy_exp(out, **RESUME, resume=True)
    params = ppo.PPOParams(**{**exp.stage_params("ppo"), "vector": resume_in, "workers": 2})
    ppo.train(exp, RunContext(out_dir=out), params, env_fns=noisy_fns(3))
    got = run_outputs(out)
    assert got["train.csv"] == want["train.csv"]
    assert got["checkpoint"] == want["checkpoint"]
    assert got["policy.pt"] == want["policy.pt"]


class NoisePolicy:
    """Actions = 0.8 x the noise (a rollout's `Policy` without a network)."""

    def act(self, obs, noise):
        return (0.8 * noise).astype(np.float32), np.zeros(len(obs), np.float32)


def test_replay_rebuilds_episodes_of_every_length_in_an_async_vector_env():
    """A rollout's journal (episodes begun by a seed or mid-rollout from an RNG state, of different
    lengths) replayed on a fresh gymnasium AsyncVectorEnv (`reset_mask`): the envs then continue as
    the live ones bit for bit; one changed action is a ReplayError."""
    from agents.vector import AsyncVectorEnv, SyncVectorEnv, set_env_rng_states

    live = SyncVectorEnv(noisy_fns(3))
    obs, _ = live.reset(seed=11)
    journal = rollout.EpisodeJournal(3, 1)
    for i in range(3):
        journal.began(i, {"seed": 11 + i})
    noise = np.random.default_rng(0).normal(size=(50, 3, 1)).astype(np.float32)
    (roll,), _ = rollout.lockstep_rollout(live, [(0, 3)], NoisePolicy(), noise, obs, np.zeros(3, bool), lambda: False)
    journal.add_group(0, roll)
    assert all("rng" in start for start in journal.starts)  # every env reset during the 50 steps (limits 5-40)
    assert len({len(journal.actions(i)) for i in range(3)}) > 1
    fresh = AsyncVectorEnv(noisy_fns(3), shared_memory=True, context="fork")
    try:
        rollout.replay_episodes(fresh, journal, roll.next_obs, roll.autoreset)
        set_env_rng_states(fresh, roll.rngs)
        for a in np.random.default_rng(1).uniform(-1, 1, (60, 3, 1)).astype(np.float32):
            for x, y in zip(live.step(a)[:4], fresh.step(a)[:4]):
                assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
        i = max(range(3), key=lambda k: len(journal.actions(k)))
        journal.actions(i)[-1] += 0.25
        with pytest.raises(rollout.ReplayError, match=f"env {i}: the replayed episode"):
            rollout.replay_episodes(fresh, journal, roll.next_obs, roll.autoreset)
    finally:
        fresh.close()
        live.close()


def test_a_checkpoint_whose_episodes_do_not_replay_is_a_clear_error(tmp_path):
    """A journal that does not rebuild the checkpoint's observations (here one action changed), or a
    checkpoint of another number of envs, stops the resume with a CheckpointError (naming the env);
    nothing is trained or written."""
    exp = toy_exp(tmp_path, **RESUME)
    with pytest.raises(KeyboardInterrupt):
        ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=noisy_fns(3), on_update=_ctrl_c_after(2))
    path = tmp_path / ppo.CHECKPOINT_NAME
    blob = ppo.load_checkpoint(path)
    i = max(range(3), key=lambda k: len(blob["episodes"][k]["actions"]))
    blob["episodes"][i]["actions"][0, 0] += 0.5
    torch.save(blob, path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    with pytest.raises(CheckpointError, match=f"cannot continue the episodes in progress: env {i}: "):
        ppo.train(toy_exp(tmp_path, **RESUME, resume=True), RunContext(out_dir=tmp_path), env_fns=noisy_fns(3))
    with pytest.raises(CheckpointError, match="holds the state of 3 envs; train.ppo.num_envs is 2"):
        ppo.train(toy_exp(tmp_path, **{**RESUME, "num_envs": 2}, resume=True), RunContext(out_dir=tmp_path),
                  env_fns=noisy_fns(2))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before


def test_a_checkpoint_without_a_journal_resumes_with_fresh_episodes(tmp_path):
    """A checkpoint of an older version (no episode journal) still resumes: the episodes in progress
    restart from the checkpoint's env generators, with a warning."""
    exp = toy_exp(tmp_path, **RESUME)
    with pytest.raises(KeyboardInterrupt):
        ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=noisy_fns(3), on_update=_ctrl_c_after(2))
    path = tmp_path / ppo.CHECKPOINT_NAME
    blob = ppo.load_checkpoint(path)
    for key in ("episodes", "next_obs", "autoreset", "episode_sums"):
        del blob[key]
    torch.save(blob, path)
    caplog = Messages()
    logging.getLogger("pwl").addHandler(caplog)
    try:
        ppo.train(toy_exp(tmp_path, **RESUME, resume=True), RunContext(out_dir=tmp_path), env_fns=noisy_fns(3))
    finally:
        logging.getLogger("pwl").removeHandler(caplog)
    assert "predates the episode journal" in caplog.text
    log = rows(tmp_path / "train.csv")
    assert [int(r["update"]) for r in log] == list(range(1, len(log) + 1)) and int(log[-1]["global_step"]) >= 360
    journal = rollout.EpisodeJournal.from_state(ppo.load_checkpoint(path)["episodes"], 1)  # the next ones have one
    assert all(journal.starts)


def test_sigkilled_run_resumes_to_the_uninterrupted_runs_files(tmp_path):
    """`python -m pwl.run` of a small ppo + eval experiment (the real env, checkpoint_every 1, 3 s
    episodes across the 16-step rollouts) killed with SIGKILL once train.csv has 2 rows, then run
    again with `--set train.ppo.resume=true`: policy.pt and episodes.csv are the uninterrupted run's
    byte for byte, train.csv too but for its timing columns. (Only the killed run is a subprocess.)"""
    import subprocess
    import sys
    import time

    from pwl.app.pipeline.run import main

    root = Path(__file__).resolve().parent.parent
    skir = root / "assets" / "tracks" / "skir"
    exp = tmp_path / "kill.yaml"
    exp.write_text(f"""
name: kill
seed: 4
stages: [ppo, eval]
track: {{map: {skir / 'skir_map.yaml'}, raceline: {skir / 'skir_raceline.csv'}}}
obstacles: {{layout: 2obs}}
env: {{predict_time: 2.0, time_limit_s: 3.0}}
agent: {{name: ppo}}
train:
  ppo: {{total_steps: 320, num_envs: 2, num_steps: 16, update_epochs: 1, num_minibatches: 2, hidden: 16, layers: 1,
         obs_norm_steps: 20, checkpoint_every: 1, progress_bar: false, vector: sync}}
eval: {{episodes: 2, video: false, progress_bar: false}}
output: {tmp_path / 'out'}
""")
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}

    def outputs() -> dict:
        return {"policy.pt": (out / "policy.pt").read_bytes(), "episodes.csv": (out / "episodes.csv").read_bytes(),
                "train.csv": [{k: v for k, v in r.items() if k not in TIMING} for r in rows(out / "train.csv")]}

    assert main([str(exp)]) == 0  # the uninterrupted run (in this process: the files do not depend on it)
    want = outputs()
    assert len(want["train.csv"]) >= 8
    shutil.rmtree(out)

    proc = subprocess.Popen([sys.executable, "-m", "pwl.run", str(exp)], cwd=root, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "train.csv").is_file() and len((out / "train.csv").read_text().splitlines()) >= 3:  # header + 2
            break
        time.sleep(0.01)
    proc.kill()  # SIGKILL: no handler, no checkpoint of its own
    assert proc.wait(timeout=60) == -signal.SIGKILL
    blob = ppo.load_checkpoint(out / ppo.CHECKPOINT_NAME)
    assert 1 <= blob["update"] < len(want["train.csv"])
    assert main([str(exp), "--set", "train.ppo.resume=true"]) == 0
    got = outputs()
    assert got["train.csv"] == want["train.csv"]
    assert got["policy.pt"] == want["policy.pt"] and got["episodes.csv"] == want["episodes.csv"]


class CtrlCEnv(ReachEnv):
    """Presses Ctrl-C in the middle of the third rollout (step 300 of this env; 128 per rollout)."""

    def step(self, action):
        self.count = getattr(self, "count", 0) + 1
        if self.count == 300:
            os.kill(os.getpid(), signal.SIGINT)
        return super().step(action)


class CtrlCParentEnv(CtrlCEnv):
    """CtrlCEnv in a batched worker (which ignores SIGINT): presses Ctrl-C in the trainer's process."""

    def step(self, action):
        self.count = getattr(self, "count", 0) + 1
        if self.count == 300:
            os.kill(os.getppid(), signal.SIGINT)
        return ReachEnv.step(self, action)


@pytest.mark.parametrize("vector", ["sync", "batched"])
def test_ctrl_c_mid_rollout_checkpoints_the_last_update(tmp_path, vector):
    """Batched: the Ctrl-C stops both workers' rollouts (the other worker's too, mid-rollout), and the
    checkpoint then asks the workers for their RNG states."""
    exp = toy_exp(tmp_path, total_steps=10_000, vector=vector, workers=2)
    env = CtrlCEnv if vector == "sync" else CtrlCParentEnv  # sync: the env signals its own process, the trainer's
    with pytest.raises(KeyboardInterrupt):
        ppo.train(exp, RunContext(out_dir=tmp_path), env_fns=[env] + toy_fns(3))
    log = rows(tmp_path / "train.csv")
    blob = ppo.load_checkpoint(tmp_path / ppo.CHECKPOINT_NAME)
    assert len(log) == 2 and blob["update"] == 2
    assert blob["global_step"] == int(log[-1]["global_step"])  # the partial rollout's steps are not counted
    assert [r["update"] for r in blob["rows"]] == [1, 2]


