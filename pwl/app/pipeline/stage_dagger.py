"""Stage `dagger` (between `bc` and `ppo`): DAgger rounds with the lattice planner as the expert.

Takes the run's demonstrations (collect) and BC policy (bc), runs `agents.dagger.dagger`, writes
dagger_policy.pt (the checkpoint later stages start from), dagger_train.csv (one row per BC
report, with the round and the on-policy lap rate of its rollouts) and dagger_demos.npz (the
aggregated, expert-labelled data set: the demonstrations a later `ppo` stage with
`train.ppo.bc_coef > 0` is regularised towards).
"""
from __future__ import annotations

import json
import logging

from agents.bc import dataset_meta, load_dataset, plan_shift, save_dataset
from agents.dagger import DaggerParams, dagger  # noqa: F401  (DaggerParams: the stage registry)
from agents.policy import CheckpointError, load_policy, save_policy
from pwl.app.pipeline.workers import stream_envs
from pwl.core import registry
from pwl.core.results import CsvLog

log = logging.getLogger("pwl")

DAGGER_POLICY, DAGGER_CSV, DAGGER_DEMOS = "dagger_policy.pt", "dagger_train.csv", "dagger_demos.npz"
COLUMNS = ["round", "rollout_lap_rate", "rollout_collision_rate", "rollout_episodes", "dataset", "samples", "loss",
           "val_loss", "eval_return", "eval_lap_rate", "eval_mean_cte_m", "wall_time_s"]


def dagger_stage(exp, ctx) -> None:
    params = DaggerParams(**exp.stage_params("dagger"))
    exp = exp.with_occluded_share(params.occluded_share)
    if ctx.dataset is None or ctx.checkpoint is None:
        raise CheckpointError("stage dagger needs the demonstrations and the policy of `collect` and `bc` before it")
    env = ctx.make_env(exp)
    data, meta = load_dataset(ctx.dataset, expect=dataset_meta(exp, env))
    if "expert" not in data:
        raise CheckpointError(f"stage dagger: {ctx.dataset} has no expert offsets (train.collect.expert)")
    actor, _ = load_policy(ctx.checkpoint, env.obs_spec)
    actor.train()
    expert = registry.make("agent", params.expert, obs_spec=env.obs_spec, action_dim=env.action_space.shape[0],
                           **params.expert_params)
    with CsvLog(ctx.out_dir / DAGGER_CSV, COLUMNS) as train_log, \
            stream_envs(exp, ctx, params.streams, "dagger") as envs:
        rows, obs, labels = dagger(actor, data["obs"], data["expert"], env, expert, params, seed=exp.seed + 700_000,
                                   eval_seed=exp.seed + 500_000, log=train_log, stream_envs=envs,
                                   episode_step=data.get("episode_step"), shift=plan_shift(env.obs_spec))
    demos = ctx.out_dir / DAGGER_DEMOS
    save_dataset(demos, {"obs": obs, "expert": labels}, {**meta, "dagger_rounds": params.rounds})
    ctx.dataset = demos
    path = ctx.out_dir / DAGGER_POLICY
    save_policy(path, actor, env.obs_spec, "bc", exp.model_dump(mode="json"), target="expert",
                dataset_meta=json.dumps(meta))
    ctx.checkpoint = path
    for r in rows:
        log.info(f"dagger round {r['round']}: rollout lap rate {r['rollout_lap_rate']:.2f} "
                 f"({r['rollout_episodes']} episodes), data {r['dataset']}, val loss {r['val_loss']:.4f}")
