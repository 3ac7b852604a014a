"""`agent: guarded`: a learned planner with a runtime monitor that hands the step to the lattice when the
learned plan would not clear a box (docs/nudging.md, "A guarded student").

Per planning step: the student (a policy.pt, regression or candidates head) plans; the monitor takes the scan's
obstacle points (`LatticeAgent.points`: the clusters short enough to be boxes) and simulates a Pure Pursuit car
on the student's plan (agents/closed_loop.py, the env's own kernel); when that car's body comes within
`margin_m` of an obstacle point, the lattice plans the step instead (with its own closed-loop check, `lattice`).
Without obstacle points nothing is simulated. The lattice keeps the plan that was driven as its memory (its
consistency and side-keeping costs), and both share the monitor's estimate of the car's speed and steering.

Per episode `stats` (episodes.csv `agent_*`): `steps`, `fallbacks` (the steps the lattice planned) and
`monitored` (the steps with obstacle points, where a rollout ran).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np
import pydantic

from agents.lattice import LatticeAgent
from agents.policy import PolicyAgent
from pwl.core.interfaces import Agent, StrictModel
from pwl.core.registry import register


class GuardedParams(StrictModel):
    checkpoint: Optional[Path] = None  # the student's policy.pt
    allow_model_mismatch: bool = False
    margin_m: float = pydantic.Field(0.15, ge=0, le=2, description="the simulated car's clearance to obstacle "
                                     "points the student's plan needs")
    lattice: dict[str, Any] = {"closed_loop_checks": 8, "closed_loop_margin_m": 0.15}  # the fallback's params


@register("agent", "guarded")
class GuardedAgent(Agent):
    """The student's plan when its simulated car clears the obstacles by `margin_m`, else the lattice's."""

    Params = GuardedParams
    needs_checkpoint = True
    name = "guarded"

    def __init__(self, obs_spec: dict[str, Any], action_dim: int, seed: int = 0, **params: Any):
        super().__init__(obs_spec, action_dim, **params)
        p = self.params
        self.student = PolicyAgent(obs_spec, action_dim, seed=seed, checkpoint=p.checkpoint,
                                   allow_model_mismatch=p.allow_model_mismatch)
        self.lattice = LatticeAgent(obs_spec, action_dim, **p.lattice)
        lat = self.lattice
        if lat.with_speed:
            from agents.lattice import LatticeError

            raise LatticeError("agent guarded plans offsets only (env.action offsets)")
        self._shared = lat.closed_loop is not None  # one estimate of the car's speed and steering for both
        self.check = lat.closed_loop if self._shared else lat.new_closed_loop()
        speed = obs_spec.get("speed")
        self._speed = float(speed) if speed else None
        self.stats = {"steps": 0, "fallbacks": 0, "monitored": 0}

    def reset(self) -> None:
        self.student.reset()
        self.lattice.reset()
        self.check.reset()
        self.stats = {k: 0 for k in self.stats}

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        lat, stats = self.lattice, self.stats
        stats["steps"] += 1
        offsets = self.student.act(obs, deterministic)
        o = np.asarray(obs, dtype=float)
        path = o[lat._path].reshape(lat.H, 2)
        pts, small = lat.path_points(o[lat._lidar], path)
        boxes = pts[small]
        ego = lat.observed_speed(o)
        speed = self._speed if self._speed is not None else float(
            np.sum(np.hypot(*np.diff(path, axis=0).T)) / lat._predict_time)
        rows = self.check.rollout(path, offsets, speed, ego)
        if len(boxes):
            stats["monitored"] += 1
            if self.check.clearance(rows, boxes) < self.params.margin_m:
                stats["fallbacks"] += 1
                plan = lat.act(obs)
                if not self._shared:  # the lattice did not advance the estimate with its own rollout
                    self.check.advance(self.check.rollout(path, plan, speed, ego))
                return plan
        self.check.advance(rows)
        lat.prev = np.asarray(offsets, dtype=float)  # the lattice's memory: the plan that was driven
        k = int(np.argmax(np.abs(lat.prev)))
        lat.prev_target = float(lat.prev[k])
        return offsets
