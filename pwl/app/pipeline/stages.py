"""The stages an experiment can run, registered as kind "stage" (`stages: [collect, bc, ppo, eval]`).

A `Stage` is a function `run(exp, ctx)` with its `train.<name>` params model, the files it writes
in the run folder (each stage under its own names) and what it hands later stages (`produces`: a
RunContext field -> one of its files; a later stage's checkpoint need not exist when the file is
validated). `complete(out_dir)` says whether its outputs are all there, so a resumed run
(`--set train.ppo.resume=true`) skips the complete stages at the head of the pipeline
(pwl/app/pipeline/run.py). The algorithms live in `agents` (BC, PPO) and take the env from here: agents
never import `envs` (docs/design.md, layers).

Files: collect -> demos.npz; bc -> bc_policy.pt, bc_train.csv; ppo -> policy.pt, train.csv,
ppo_checkpoint.pt; eval -> episodes.csv (+ videos). `policy.pt` and `train.csv` are the run's final
policy and its training log: PPO's, or in a run whose last training stage is bc, copies of bc's.
"""
from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from agents.bc import (BCParams, CollectParams, collect, dataset_meta, load_dataset, plan_shift,
                       sample_weights, save_dataset, train_bc)
from agents.candidates import CandidateActor
from agents.networks import Actor, ConvActor, conv_spec
from agents.policy import CheckpointError, save_policy
from agents.ppo import CHECKPOINT_NAME, CSV_NAME, POLICY_NAME, PPOParams, is_finished, train
from pwl.core.interfaces import StrictModel
from pwl.core.registry import register
from pwl.app.pipeline.select import SELECTION_CSV, select_snapshot
from pwl.app.pipeline.workers import build_worker_env, stream_envs
from pwl.core.results import CsvLog, atomic_write_bytes

log = logging.getLogger("pwl")


@dataclass
class RunContext:
    """What stages hand each other within one run."""

    out_dir: Path
    raceline: Path | None = None  # computed raceline when track.raceline is "optimize"
    checkpoint: Path | None = None  # the latest policy written by a training stage
    dataset: Path | None = None  # the latest demonstrations written by `collect` (or `dagger`)

    def make_env(self, exp, **overrides):
        """A fresh env for the experiment's env sections (each stage and worker builds its own)."""
        from envs.path_env import PathPlanningEnv

        return PathPlanningEnv(exp.env_config(self.raceline), **overrides)


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline `stages: [...]` (registered as kind "stage")."""

    name: str
    run: Callable[[Any, RunContext], None]
    params: type[StrictModel]  # `train.<name>`, validated before anything runs
    outputs: tuple[str, ...] = ()  # the files it writes in the run folder
    produces: dict[str, str] = field(default_factory=dict)  # RunContext field -> the output it points to
    done: Optional[Callable[[Any, Path], bool]] = None  # more than "the files exist" (PPO: budget reached)
    resumable: bool = True  # False: re-run on resume whatever exists (eval: cheap, and its inputs may change)

    def __call__(self, exp, ctx: RunContext) -> None:
        self.run(exp, ctx)

    def complete(self, out_dir: Path, exp=None) -> bool:
        """Whether `out_dir` holds this stage's finished outputs (every file is written atomically)."""
        if not self.resumable or not self.outputs:
            return False
        if not all((Path(out_dir) / f).is_file() for f in self.outputs):
            return False
        return self.done is None or self.done(exp, Path(out_dir))

    def restore(self, ctx: RunContext) -> None:
        """Point the context at the outputs of a skipped (complete) run of this stage."""
        for attr, name in self.produces.items():
            setattr(ctx, attr, ctx.out_dir / name)


def resuming(exp) -> bool:
    """A run continues the one in its folder if a stage asks to (`train.ppo.resume: true`)."""
    return any(exp.stage_params(stage).get("resume", False) for stage in exp.stages)


def _last_trainer(exp, stage: str) -> bool:
    """No stage after `stage` writes a policy (so `stage`'s is the run's final policy.pt)."""
    later = exp.stages[exp.stages.index(stage) + 1:] if stage in exp.stages else []
    return not any("checkpoint" in STAGES[s].produces for s in later if s in STAGES)


class EvalStageParams(StrictModel):
    """`eval` is configured by the top-level `eval:` section, not by `train.eval`."""


def eval_stage(exp, ctx: RunContext) -> None:
    from pwl.app.pipeline.evaluate import build_agent, eval_track_sets, evaluate

    exp = exp.for_eval()
    env = ctx.make_env(exp)
    agent = build_agent(exp, env, ctx.checkpoint)
    rows = evaluate(exp, env, agent, ctx.out_dir)
    laps = sum(r["lap_completed"] for r in rows)
    coll = sum(r["collided"] for r in rows)
    log.info(f"eval: {laps}/{len(rows)} laps, {coll} collisions -> {ctx.out_dir / 'episodes.csv'}")
    if exp.eval.tracks:  # more track sets (e.g. unseen tracks): <output>/eval_<name>/
        eval_track_sets(exp, ctx, agent)



def collect_stage(exp, ctx) -> None:
    params = CollectParams(**exp.stage_params("collect"))
    exp = exp.with_occluded_share(params.occluded_share)
    env = ctx.make_env(exp)
    t0 = time.perf_counter()
    with stream_envs(exp, ctx, params.streams, "collect") as envs:
        data = collect(exp, env, params, seed=exp.seed, stream_envs=envs)
    path = ctx.out_dir / "demos.npz"
    save_dataset(path, data, {**dataset_meta(exp, env), "steer_noise": params.steer_noise,
                              "noise_fraction": params.noise_fraction, "expert": params.expert})
    ctx.dataset = path
    log.info(f"collect: {len(data['obs'])} samples from {int(data['episodes'])} episodes in "
          f"{time.perf_counter() - t0:.1f} s -> {path}")



def bc_stage(exp, ctx) -> None:
    params = BCParams(**exp.stage_params("bc"))
    env = ctx.make_env(exp)
    dataset = params.dataset or ctx.dataset
    if dataset is None:
        raise CheckpointError("stage bc needs demonstrations: run `collect` first or set train.bc.dataset")
    data, meta = load_dataset(dataset, expect=dataset_meta(exp, env))
    obs = data["obs"]
    keep = None
    if params.target == "zero":
        labels = np.zeros((len(obs), env.action_space.shape[0]), dtype=np.float32)
    elif params.target == "expert":
        if "expert" not in data:
            raise CheckpointError(f"train.bc.target expert: {dataset} has no expert offsets "
                                  "(collect it with train.collect.expert, e.g. lattice)")
        labels = data["expert"]
    else:
        keep = data["expert_path_valid"]
        obs, labels = obs[keep], data["expert_path"][keep]
    weights = None
    if params.weight.kind != "none":  # on the labels in episode order, then the same samples as obs
        full = labels if keep is None else data["expert_path"]
        weights = sample_weights(full, params.weight, data.get("episode_step"), plan_shift(env.obs_spec),
                                 offsets=int(env.obs_spec["horizon"]))
        weights = weights if keep is None else weights[keep]
        log.info(f"bc: weight {params.weight.kind}: {float((weights > 1).mean()):.1%} of the samples weigh "
                 f"{1 + params.weight.gain:g}")
    torch.manual_seed(exp.seed)
    generator = torch.Generator().manual_seed(exp.seed)
    net = params.network
    if params.head.kind == "candidates":  # a classifier of the teacher's candidates (agents/candidates.py)
        actor = CandidateActor(obs.shape[1], env.obs_spec, exp.stage_params("collect")["expert_params"],
                               out_std=params.init_out_std)
        labels = actor.table.labels(obs, labels)
        log.info(f"bc: head candidates: {actor.table.size} classes, {len(np.unique(labels))} of them in the labels")
    elif net.kind == "conv1d":  # a 1-D convolution over the beams first (agents.networks.ConvActor)
        actor = ConvActor(obs.shape[1], labels.shape[1], out_std=params.init_out_std,
                          conv=conv_spec(env.obs_spec, net.channels, net.kernel, net.stride))
    else:
        actor = Actor(obs.shape[1], labels.shape[1], out_std=params.init_out_std)
    with CsvLog(ctx.out_dir / BC_CSV, ["samples", "loss", "val_loss", "eval_return", "eval_lap_rate",
                                           "eval_mean_cte_m", "wall_time_s"]) as train_log:
        rows = train_bc(actor, obs, labels, params, generator, env, eval_seed=exp.seed + 500_000, log=train_log,
                        weights=weights)
    path = ctx.out_dir / BC_POLICY
    save_policy(path, actor, env.obs_spec, "bc", exp.model_dump(mode="json"),
                target=params.target, dataset_meta=json.dumps(meta))
    ctx.checkpoint = path
    if _last_trainer(exp, "bc"):  # the run's final policy and log, under the names eval and the plots read
        for src, dst in ((BC_POLICY, POLICY_NAME), (BC_CSV, CSV_NAME)):
            atomic_write_bytes(ctx.out_dir / dst, (ctx.out_dir / src).read_bytes())
    last = rows[-1]
    log.info(f"bc: {last['samples']} samples, loss {last['loss']:.4f}, val {last['val_loss']:.4f}, "
          f"lap rate {last.get('eval_lap_rate', float('nan')):.2f} in {last['wall_time_s']:.1f} s -> {path}")


def _bc_done(exp, out_dir: Path) -> bool:
    return not _last_trainer(exp, "bc") or all((out_dir / f).is_file() for f in (POLICY_NAME, CSV_NAME))


def ppo_stage(exp, ctx) -> None:
    """Train PPO (from `agent.init`, or the checkpoint of an earlier stage such as `bc`); eval sees policy.pt."""
    params = PPOParams(**exp.stage_params("ppo"))
    env_config = exp.with_obstacles_count(params.obstacles_count).env_config(ctx.raceline)
    env_fns = [partial(build_worker_env, env_config) for _ in range(params.num_envs)]
    demos = None
    if params.bc_coef > 0:  # regularised towards the expert's labels (checked by pwl/app/pipeline/checks.py)
        dataset = params.bc_dataset or ctx.dataset
        if dataset is None:
            raise CheckpointError("train.ppo.bc_coef > 0 needs expert demonstrations (train.ppo.bc_dataset)")
        data, _ = load_dataset(dataset)
        demos = (data["obs"], data["expert"])
        log.info(f"ppo: BC term x{params.bc_coef} on {len(demos[0])} expert-labelled observations of {dataset}")
    ctx.checkpoint = train(exp, ctx, params, env_fns=env_fns, demos=demos)
    log.info(f"ppo: policy -> {ctx.checkpoint}")
    if params.select is not None:  # policy.pt: the snapshot that laps the validation episodes best
        ctx.checkpoint = select_snapshot(exp, ctx, params.select)


def _ppo_done(exp, out_dir: Path) -> bool:
    """Trained to the budget, and (with `train.ppo.select`) the snapshot chosen."""
    params = exp.stage_params("ppo")
    return is_finished(out_dir, params["total_steps"]) and (not params.get("select")
                                                           or (out_dir / SELECTION_CSV).is_file())


BC_POLICY, BC_CSV = "bc_policy.pt", "bc_train.csv"
STAGES = {stage.name: stage for stage in (
    Stage("collect", collect_stage, CollectParams, outputs=("demos.npz",), produces={"dataset": "demos.npz"}),
    Stage("bc", bc_stage, BCParams, outputs=(BC_POLICY, BC_CSV), produces={"checkpoint": BC_POLICY},
          done=_bc_done),
    Stage("ppo", ppo_stage, PPOParams, outputs=(POLICY_NAME, CSV_NAME, CHECKPOINT_NAME),
          produces={"checkpoint": POLICY_NAME},
          done=_ppo_done),
    Stage("eval", eval_stage, EvalStageParams, outputs=("episodes.csv",), resumable=False),
)}
from pwl.app.pipeline.stage_dagger import (DAGGER_CSV, DAGGER_DEMOS, DAGGER_POLICY, DaggerParams,  # noqa: E402
                                  dagger_stage)

STAGES["dagger"] = Stage("dagger", dagger_stage, DaggerParams, outputs=(DAGGER_POLICY, DAGGER_CSV, DAGGER_DEMOS),
                         produces={"checkpoint": DAGGER_POLICY, "dataset": DAGGER_DEMOS})
for _stage in STAGES.values():
    register("stage", _stage.name)(_stage)
