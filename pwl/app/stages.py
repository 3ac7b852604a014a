"""The stages an experiment can run, registered as kind "stage" (`stages: [collect, bc, ppo, eval]`).

A stage is `fn(exp, ctx) -> None`; it may declare `produces = ("checkpoint",)` so that a later
stage's checkpoint need not exist when the file is validated. The algorithms live in `agents`
(BC, PPO) and take the env from here: agents never import `envs` (docs/design.md, layers).
"""
from __future__ import annotations

import json
import logging
import multiprocessing
import signal
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

from agents.bc import (BCParams, CollectParams, collect, dataset_meta, load_dataset,
                       save_dataset, train_bc)
from agents.networks import Actor
from agents.policy import CheckpointError, save_policy
from agents.ppo import PPOParams, train
from pwl.core.interfaces import StrictModel
from pwl.core.registry import register
from pwl.core.results import CsvLog
from pwl.core.threads import limit_threads

log = logging.getLogger("pwl")


@dataclass
class RunContext:
    """What stages hand each other within one run."""

    out_dir: Path
    raceline: Path | None = None  # computed raceline when track.raceline is "optimize"
    checkpoint: Path | None = None  # the latest policy written by a training stage
    dataset: Path | None = None  # the latest demonstrations written by `collect`

    def make_env(self, exp, **overrides):
        """A fresh env for the experiment's env sections (each stage and worker builds its own)."""
        from envs.path_env import PathPlanningEnv

        return PathPlanningEnv(exp.env_config(self.raceline), **overrides)


def build_worker_env(env_config):
    """One env (runs inside the worker for AsyncVectorEnv): 1 torch/BLAS thread, Ctrl-C left to the parent."""
    limit_threads()
    torch.set_num_threads(1)
    if multiprocessing.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the trainer checkpoints and closes us
    from envs.path_env import PathPlanningEnv

    return PathPlanningEnv(env_config)


class EvalStageParams(StrictModel):
    """`eval` is configured by the top-level `eval:` section, not by `train.eval`."""


@register("stage", "eval")
def eval_stage(exp, ctx: RunContext) -> None:
    from pwl.app.evaluate import build_agent, evaluate

    env = ctx.make_env(exp)
    agent = build_agent(exp, env, ctx.checkpoint)
    rows = evaluate(exp, env, agent, ctx.out_dir)
    laps = sum(r["lap_completed"] for r in rows)
    coll = sum(r["collided"] for r in rows)
    log.info(f"eval: {laps}/{len(rows)} laps, {coll} collisions -> {ctx.out_dir / 'episodes.csv'}")


eval_stage.Params = EvalStageParams


@register("stage", "collect")
def collect_stage(exp, ctx) -> None:
    params = CollectParams(**exp.stage_params("collect"))
    env = ctx.make_env(exp)
    t0 = time.perf_counter()
    data = collect(exp, env, params, seed=exp.seed)
    path = ctx.out_dir / "demos.npz"
    save_dataset(path, data, {**dataset_meta(exp, env), "steer_noise": params.steer_noise,
                              "noise_fraction": params.noise_fraction})
    ctx.dataset = path
    log.info(f"collect: {len(data['obs'])} samples from {int(data['episodes'])} episodes in "
          f"{time.perf_counter() - t0:.1f} s -> {path}")


collect_stage.Params = CollectParams
collect_stage.produces = ("dataset",)


@register("stage", "bc")
def bc_stage(exp, ctx) -> None:
    params = BCParams(**exp.stage_params("bc"))
    env = ctx.make_env(exp)
    dataset = params.dataset or ctx.dataset
    if dataset is None:
        raise CheckpointError("stage bc needs demonstrations: run `collect` first or set train.bc.dataset")
    data, meta = load_dataset(dataset, expect=dataset_meta(exp, env))
    obs = data["obs"]
    if params.target == "zero":
        labels = np.zeros((len(obs), env.action_space.shape[0]), dtype=np.float32)
    else:
        keep = data["expert_path_valid"]
        obs, labels = obs[keep], data["expert_path"][keep]
    torch.manual_seed(exp.seed)
    generator = torch.Generator().manual_seed(exp.seed)
    actor = Actor(obs.shape[1], labels.shape[1], out_std=params.init_out_std)
    with CsvLog(ctx.out_dir / "train.csv", ["samples", "loss", "val_loss", "eval_return", "eval_lap_rate",
                                           "eval_mean_cte_m", "wall_time_s"]) as log:
        rows = train_bc(actor, obs, labels, params, generator, env, eval_seed=exp.seed + 500_000, log=log)
    path = ctx.out_dir / "policy.pt"
    save_policy(path, actor, env.obs_spec, "bc", exp.model_dump(mode="json"),
                target=params.target, dataset_meta=json.dumps(meta))
    ctx.checkpoint = path
    last = rows[-1]
    log.info(f"bc: {last['samples']} samples, loss {last['loss']:.4f}, val {last['val_loss']:.4f}, "
          f"lap rate {last.get('eval_lap_rate', float('nan')):.2f} in {last['wall_time_s']:.1f} s -> {path}")


bc_stage.Params = BCParams
bc_stage.produces = ("checkpoint",)


@register("stage", "ppo")
def ppo_stage(exp, ctx) -> None:
    """Train PPO (from `agent.init`, or the checkpoint of an earlier stage such as `bc`); eval sees policy.pt."""
    params = PPOParams(**exp.stage_params("ppo"))
    env_config = exp.env_config(ctx.raceline)
    env_fns = [partial(build_worker_env, env_config) for _ in range(params.num_envs)]
    ctx.checkpoint = train(exp, ctx, params, env_fns=env_fns)
    log.info(f"ppo: policy -> {ctx.checkpoint}")


ppo_stage.Params = PPOParams
ppo_stage.produces = ("checkpoint",)
