"""A classifier head for the lattice's student (`train.bc.head: {kind: candidates}`).

The lattice planner (agents/lattice.py) picks one of its C candidates per planning step: quintic
transitions from the car's own lateral offset e and heading slope to a target offset, held, back to
0, sampled at the H horizon stations. Per candidate the offsets are linear in the start state,
clip(P0 + e P1 + slope P2) with fixed (C, H) tables P0, P1, P2 for fixed stations (env.speed), so
the candidates of an observation cost a few multiply-adds. The student with this head outputs C
logits; its label is the index of the candidate whose offsets equal the expert's offsets (nearest in
L2; a label farther than `LABEL_TOL` from every candidate is refused: another expert, or options such
as env.action offsets_speed); its loss is the cross-entropy; its action is the argmax's candidate,
computed from the observation with the lattice's own code (`LatticeAgent.path_candidates`).

Torch and numpy forward passes give the logits; PPO and PPO's numpy rollout policy take the regression
actor only and refuse this one; the ONNX export (pwl/app/deploy/export.py `candidate_nodes`) writes the
argmax and the candidate tables into the graph.
"""
from __future__ import annotations

from typing import Any, Literal

import numpy as np
import pydantic
import torch

from agents.networks import Actor
from pwl.core.errors import UserError
from pwl.core.interfaces import StrictModel

LABEL_TOL = 1e-6  # m: an expert label must be a candidate to this L2 distance


class HeadError(UserError):
    """The candidates head cannot be built or trained with these settings or data."""


class HeadParams(StrictModel):
    """What the actor outputs (`train.bc.head`, `train.dagger.head`): the H offsets (`offsets`, regression, the
    default) or the logits of the lattice's candidates (`candidates`, a classifier; its classes are the
    candidates of the lattice with `train.collect.expert_params`); `label_smoothing`: of the cross-entropy."""

    kind: Literal["offsets", "candidates"] = "offsets"
    label_smoothing: float = pydantic.Field(0.0, ge=0, lt=1)


class CandidateTable:
    """The lattice's candidates for an obs spec and lattice params (the classes of the head)."""

    def __init__(self, obs_spec: dict[str, Any], lattice: dict[str, Any] | None = None):
        from agents.lattice import LatticeAgent

        if obs_spec.get("action", "offsets") != "offsets":
            raise HeadError(f"a candidates head needs env.action offsets (has {obs_spec.get('action')}): the "
                            "lattice's speed entry is not one of its candidates")
        self.params = dict(lattice or {})
        self.lattice = LatticeAgent(obs_spec, int(obs_spec["horizon"]), **self.params)
        self._path, self.H = self.lattice._path, self.lattice.H

    @property
    def size(self) -> int:
        return self.lattice.candidates

    def path(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=float)[self._path].reshape(self.H, 2)

    def offsets(self, obs: np.ndarray, rows=None) -> np.ndarray:
        """(C, H) offsets of every candidate (or of `rows`) for one observation, as the lattice plans them."""
        return self.lattice.path_candidates(self.path(obs), rows)

    def labels(self, obs: np.ndarray, expert: np.ndarray, what: str = "train.bc.head candidates") -> np.ndarray:
        """Index (n,) of the candidate nearest (L2) to each expert label; HeadError if one is farther than
        LABEL_TOL."""
        expert = np.asarray(expert, dtype=float)
        if expert.ndim != 2 or expert.shape[1] != self.H or len(expert) != len(obs):
            raise HeadError(f"{what}: expert labels of shape {expert.shape}, expected ({len(obs)}, {self.H})")
        out = np.empty(len(obs), dtype=np.int64)
        far, worst = 0, 0.0
        for i, (o, y) in enumerate(zip(obs, expert)):
            dist = np.linalg.norm(self.offsets(o) - y[None, :], axis=1)
            out[i] = int(np.argmin(dist))
            if dist[out[i]] > LABEL_TOL:
                far, worst = far + 1, max(worst, float(dist[out[i]]))
        if far:
            raise HeadError(f"{what}: {far} of {len(obs)} expert labels are no candidate of the lattice "
                            f"{self.params or '(default params)'} (largest distance {worst:.3g} m > {LABEL_TOL:g} m; "
                            "labelled by another expert or with other lattice params / options?)")
        return out


class CandidateActor(Actor):
    """An Actor whose outputs are the logits of the lattice's candidates; its action is the argmax's offsets."""

    def __init__(self, obs_dim: int, obs_spec: dict[str, Any], lattice: dict[str, Any] | None = None,
                 hidden: int = 256, layers: int = 4, out_std: float = 0.01):
        table = CandidateTable(obs_spec, lattice)
        super().__init__(obs_dim, table.size, hidden, layers, out_std=out_std)
        self.table = table

    def arch(self) -> dict:
        return {**super().arch(), "head": {"kind": "candidates", "lattice": dict(self.table.params)}}

    @torch.no_grad()
    def action(self, obs: np.ndarray) -> np.ndarray:
        logits = self(torch.as_tensor(obs).unsqueeze(0))[0].numpy()
        return self.table.offsets(obs, int(np.argmax(logits)))

