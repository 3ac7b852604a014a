"""A classifier head for the lattice's student (`train.bc.head: {kind: candidates}`).

The lattice planner (agents/lattice.py) picks one of its C candidates per planning step: quintic
transitions from the car's own lateral offset e and heading slope to a target offset, held, back to
0, sampled at the H horizon stations. Per candidate the offsets are linear in the start state,
clip(P0 + e P1 + slope P2) with fixed (C, H) tables P0, P1, P2 for fixed stations (env.speed), so
the candidates of an observation cost a few multiply-adds. The student with this head outputs C
logits; its label is the index of the candidate whose offsets equal the expert's offsets (nearest in
L2; a label farther than `LABEL_TOL` from every candidate is refused: another expert or other lattice
options); its loss is the cross-entropy; its action is the argmax's candidate, computed from the
observation with the lattice's own code (`LatticeAgent.path_candidates`). With env.action offsets_speed
the classes are the pairs (candidate, speed level), C x K of them (the levels the lattice tries: 1 and its
`speed_levels`), class k = candidate * K + level; a label whose speed ratio is no level (a swerve's own
speed, `swerve_lat_accel_mps2`) is refused.

Torch and numpy forward passes give the logits; PPO fine-tunes it as a policy over its classes (softmax of the
logits, agents/ppo_model.py `CandidateRolloutPolicy`, the BC term its cross-entropy); the ONNX export (pwl/app/deploy/export.py `candidate_nodes`) writes the
argmax and the candidate tables into the graph (offsets-only policies: a speed entry is refused).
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

        self.params = dict(lattice or {})
        with_speed = obs_spec.get("action", "offsets") == "offsets_speed"
        self.lattice = LatticeAgent(obs_spec, int(obs_spec["horizon"]) + with_speed, **self.params)
        self._path, self.H = self.lattice._path, self.lattice.H
        # the speed levels of the classes (the lattice's, fastest first); offsets only: none
        self.levels = np.array(self.lattice.speed_levels) if with_speed else None
        self.K = 1 if self.levels is None else len(self.levels)

    @property
    def size(self) -> int:
        return self.lattice.candidates * self.K

    def action(self, obs: np.ndarray, k: int) -> np.ndarray:
        """The env action of class k: its candidate's offsets, and its speed level (offsets_speed)."""
        offsets = self.offsets(obs, k // self.K)
        return offsets if self.levels is None else np.append(offsets, self.levels[k % self.K])

    def path(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=float)[self._path].reshape(self.H, 2)

    def offsets(self, obs: np.ndarray, rows=None) -> np.ndarray:
        """(C, H) offsets of every candidate (or of `rows`) for one observation, as the lattice plans them."""
        return self.lattice.path_candidates(self.path(obs), rows)

    def labels(self, obs: np.ndarray, expert: np.ndarray, what: str = "train.bc.head candidates") -> np.ndarray:
        """Class (n,) of each expert label: the index of the candidate nearest (L2) to its offsets (with a speed
        entry: x K + its speed level); HeadError if one is farther than LABEL_TOL."""
        expert = np.asarray(expert, dtype=float)
        width = self.H + (self.levels is not None)
        if expert.ndim != 2 or expert.shape[1] != width or len(expert) != len(obs):
            raise HeadError(f"{what}: expert labels of shape {expert.shape}, expected ({len(obs)}, {width})")
        out = np.empty(len(obs), dtype=np.int64)
        far, worst = 0, 0.0
        for i, (o, y) in enumerate(zip(obs, expert)):
            dist = np.linalg.norm(self.offsets(o) - y[None, :self.H], axis=1)
            out[i] = int(np.argmin(dist))
            if dist[out[i]] > LABEL_TOL:
                far, worst = far + 1, max(worst, float(dist[out[i]]))
        if far:
            raise HeadError(f"{what}: {far} of {len(obs)} expert labels are no candidate of the lattice "
                            f"{self.params or '(default params)'} (largest distance {worst:.3g} m > {LABEL_TOL:g} m; "
                            "labelled by another expert or with other lattice params / options?)")
        if self.levels is not None:
            gap = np.abs(expert[:, -1:] - self.levels[None, :])
            level = np.argmin(gap, axis=1)
            off = gap[np.arange(len(level)), level] > LABEL_TOL
            if off.any():
                raise HeadError(f"{what}: {int(off.sum())} of {len(obs)} expert speed ratios are no speed level of "
                                f"the lattice {self.levels.tolist()} (e.g. {float(expert[off][0, -1]):.4g}: a swerve's "
                                "own speed, agent swerve_lat_accel_mps2?)")
            out = out * self.K + level
        return out


class CandidateActor(Actor):
    """An Actor whose outputs are the logits of the lattice's classes; its action is the argmax's (offsets, and
    speed level with a speed entry)."""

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
        return self.table.action(obs, int(np.argmax(logits)))

