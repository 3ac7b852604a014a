"""DAgger (Ross et al. 2011) on top of BC: the policy drives, a planner labels what it sees.

Behavioural cloning of the lattice planner compounds its errors: the demonstrations only show
states the planner itself reaches. Each DAgger round rolls out the current BC policy (the mean
offsets; with probability `beta` per step the expert's offsets are executed instead), labels every
visited observation with the expert's offsets (the expert plans alongside, keeping its own plan
memory), adds them to the data set and continues training the same actor on the union. The env
is handed in by the app (agents never import envs).

`streams: S > 1` rolls each round out as S independent streams of steps / S (each with its own
env, expert copy and random stream), run in the worker processes of a `BatchedVectorEnv` the
app hands in (one env per stream), concatenated in stream order: the numbers depend on S, not on
how many processes ran the streams. `streams: 1` is the one serial rollout.
"""
from __future__ import annotations

import pickle
from typing import Any, Literal

import numpy as np
import pydantic
import torch

from agents.bc import (BCParams, OccludedShare, Streams, WeightParams, check_stream_envs, check_streams,
                       sample_weights, split_steps, train_bc)
from agents.candidates import HeadError, HeadParams
from agents.networks import Actor
from pwl.core.interfaces import Agent, StrictModel


class DaggerParams(StrictModel):
    """Stage `dagger`: rounds of policy rollouts labelled by the expert, then BC on the union."""

    rounds: int = pydantic.Field(3, ge=1, le=100)
    steps: int = pydantic.Field(15_000, ge=10, description="planning steps rolled out per round")
    samples: int = pydantic.Field(1_000_000, ge=1, description="BC training samples per round")
    beta: float = pydantic.Field(0.0, ge=0, le=1, description="per-step chance of executing the expert's offsets")
    expert: str = "lattice"
    expert_params: dict[str, Any] = {}
    loss: Literal["l1", "l2"] = "l1"
    lr: float = pydantic.Field(1e-4, gt=0)
    batch_size: int = pydantic.Field(256, ge=1)
    eval_episodes: int = pydantic.Field(0, ge=0, description="closed-loop episodes after each round")
    weight: WeightParams = WeightParams()  # per-sample loss weights on the union (agents/bc.py; none: plain mean)
    head: HeadParams = HeadParams()  # the head of the policy it continues (agents/candidates.py), its loss options
    streams: Streams = 1  # per round
    occluded_share: OccludedShare = 0.0
    progress_bar: bool = True

    @pydantic.model_validator(mode="after")
    def _streams_have_steps(self) -> "DaggerParams":
        return check_streams(self)


def rollout(env, actor: Actor, expert: Agent, steps: int, rng: np.random.Generator, beta: float,
            stop=None) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """`steps` planning steps of the policy (expert with prob. beta); observations, expert labels,
    and the counts of finished episodes, laps and collisions. `stop()` True: leave early (fewer steps)."""
    obs_l, lab_l, step_l = [], [], []
    laps = episodes = collisions = 0
    actor.eval()
    with torch.no_grad():
        while len(obs_l) < steps and not (stop is not None and stop()):
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            expert.reset()
            done, k = False, 0
            while not done and len(obs_l) < steps:
                label = expert.act(obs)
                step_l.append(k)
                k += 1
                obs_l.append(np.asarray(obs, dtype=np.float32))
                lab_l.append(np.asarray(label, dtype=np.float32))
                action = label if rng.random() < beta else actor.action(obs)
                obs, _, term, trunc, info = env.step(action)
                done = term or trunc
            if done:
                episodes += 1
                laps += int(info["episode_stats"]["lap_completed"])
                collisions += int(info["episode_stats"]["collided"])
    actor.train()
    return np.asarray(obs_l), np.asarray(lab_l), {"episodes": episodes, "laps": laps, "collisions": collisions,
                                                  "episode_step": np.asarray(step_l, dtype=np.int32)}


def _stream(envs, stop, actor: bytes, expert: Agent, steps: int, seed: int, beta: float):
    """One stream of a round, in a worker (agents.vector.BatchedVectorEnv.map_groups: its group is one
    env); the actor pickled to bytes (the pipe's pickler would move its weights to shared memory)."""
    return rollout(envs.envs[0], pickle.loads(actor), expert, steps, np.random.default_rng(seed), beta, stop)


def round_rollout(env, actor: Actor, expert: Agent, params: DaggerParams, rng: np.random.Generator,
                  stream_envs=None) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """One round's rollouts: serial on `env` (streams 1), else in `stream_envs`' workers (one env per
    stream); observations, labels, and the episodes with their lap and collision rates."""
    if params.streams == 1:
        obs, labels, counts = rollout(env, actor, expert, params.steps, rng, params.beta)
    else:
        check_stream_envs(stream_envs, params.streams, "dagger")
        seeds, blob = rng.integers(2**63 - 1, size=params.streams), pickle.dumps(actor)
        parts = stream_envs.map_groups(_stream, [(blob, expert, n, int(seed), params.beta) for n, seed
                                                 in zip(split_steps(params.steps, params.streams), seeds)])
        obs, labels = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        counts = {k: sum(p[2][k] for p in parts) for k in ("episodes", "laps", "collisions")}
        counts["episode_step"] = np.concatenate([p[2]["episode_step"] for p in parts])
    episodes = counts["episodes"]
    return obs, labels, {"episodes": episodes, "lap_rate": counts["laps"] / max(episodes, 1),
                         "collision_rate": counts["collisions"] / max(episodes, 1),
                         "episode_step": counts["episode_step"]}


class _RoundLog:
    """Adds the round and its rollout figures to every row train_bc logs."""

    def __init__(self, log, extra: dict[str, Any]):
        self.log, self.extra = log, extra

    def write(self, row: dict[str, Any]) -> None:
        if self.log is not None:
            self.log.write({**self.extra, **row})


def dagger(actor: Actor, obs: np.ndarray, labels: np.ndarray, env, expert: Agent, params: DaggerParams,
           seed: int, eval_seed: int, log=None, stream_envs=None, episode_step: np.ndarray | None = None,
           shift: float = 0.0) -> tuple[list[dict[str, Any]], np.ndarray, np.ndarray]:
    """Run the rounds in place on `actor`; returns one summary row per round and the aggregated
    data set (observations, expert labels), which a later `ppo` stage can regularise towards.
    `stream_envs`: the vector env of `params.streams` envs the streams run in (streams > 1).
    `episode_step` (the demonstrations' steps in their episodes) and `shift` (agents.bc.plan_shift):
    for `weight.kind: replan`, each round's weights on the union (agents.bc.sample_weights)."""
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    X, Y = obs, labels  # the union so far
    h = int(env.obs_spec["horizon"])  # a label's offsets; a speed entry follows them (env.action offsets_speed)
    if params.weight.kind == "replan" and episode_step is None:
        sample_weights(labels, params.weight, None, shift, "train.dagger.weight", h)  # the one-line refusal
    steps = episode_step
    table = getattr(actor, "table", None)  # a candidates head: train on the indices of the expert's choices
    if (table is not None) != (params.head.kind == "candidates"):
        raise HeadError(f"train.dagger.head {params.head.kind}: the policy it continues has the "
                        f"{'candidates' if table is not None else 'offsets'} head (train.bc.head)")
    what = "train.dagger.head candidates"
    classes = None if table is None else table.labels(obs, labels, what)
    summary = []
    for r in range(params.rounds):
        new_obs, new_lab, stats = round_rollout(env, actor, expert, params, rng, stream_envs)
        X, Y = np.concatenate([X, new_obs]), np.concatenate([Y, new_lab])
        if classes is not None:
            classes = np.concatenate([classes, table.labels(new_obs, new_lab, what)])
        if steps is not None:
            steps = np.concatenate([steps, stats["episode_step"]])
        weights = sample_weights(Y, params.weight, steps, shift, "train.dagger.weight", h)
        bc = BCParams(samples=params.samples, target="expert", loss=params.loss, lr=params.lr,
                      batch_size=params.batch_size, eval_every=params.samples, eval_episodes=params.eval_episodes,
                      head=params.head, progress_bar=params.progress_bar)
        extra = {"round": r + 1, "rollout_lap_rate": stats["lap_rate"], "rollout_collision_rate": stats["collision_rate"],
                 "rollout_episodes": stats["episodes"], "dataset": len(X)}
        rows = train_bc(actor, X, Y if classes is None else classes, bc, generator,
                        env if params.eval_episodes else None, eval_seed=eval_seed, log=_RoundLog(log, extra),
                        weights=weights)
        summary.append({**extra, **rows[-1]})
    return summary, X, Y
