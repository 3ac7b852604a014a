"""The stages an experiment can run, registered as kind "stage" (`stages: [collect, bc, eval]`).

A stage is `fn(exp, ctx) -> None`; it may declare `produces = ("checkpoint",)` so that a later
stage's checkpoint need not exist when the file is validated.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pwl.interfaces import StrictModel
from pwl.registry import register


@dataclass
class RunContext:
    """What stages hand each other within one run."""

    out_dir: Path
    raceline: Path | None = None  # computed raceline when track.raceline is "optimize"
    checkpoint: Path | None = None  # the latest policy written by a training stage
    dataset: Path | None = None  # the latest demonstrations written by `collect`
    extras: dict[str, Any] = field(default_factory=dict)

    def make_env(self, exp, **overrides):
        """A fresh env for the experiment's env sections (each stage and worker builds its own)."""
        from envs.path_env import PathPlanningEnv

        return PathPlanningEnv(exp.env_config(self.raceline), **overrides)


class EvalStageParams(StrictModel):
    """`eval` is configured by the top-level `eval:` section, not by `train.eval`."""


@register("stage", "eval")
def eval_stage(exp, ctx: RunContext) -> None:
    from pwl.evaluate import build_agent, evaluate

    env = ctx.make_env(exp)
    agent = build_agent(exp, env, ctx.checkpoint)
    rows = evaluate(exp, env, agent, ctx.out_dir)
    laps = sum(r["lap_completed"] for r in rows)
    coll = sum(r["collided"] for r in rows)
    print(f"eval: {laps}/{len(rows)} laps, {coll} collisions -> {ctx.out_dir / 'episodes.csv'}")


eval_stage.Params = EvalStageParams


# Stages defined next to their algorithms register themselves on import.
from agents import bc as _bc  # noqa: E402,F401
from agents import ppo as _ppo  # noqa: E402,F401
