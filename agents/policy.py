"""Policy checkpoints (`policy.pt`) and the agents that evaluate them (`bc`, `ppo`).

A checkpoint holds the actor's weights (observation normalisation included), its architecture,
the obs spec of the env it was trained on and the experiment config. Loading it on an env with
another obs spec is an error that says which entries differ.

`pwl/ros/policy.py` is the same concept on the car's side: the exported ONNX policy, with no torch.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from agents.networks import Actor, ConvActor, Critic, NumpyMLP
from pwl.core.errors import UserError
from pwl.core.interfaces import Agent, StrictModel
from pwl.core.registry import register
from pwl.core.results import atomic_write_bytes

FORMAT = "pwl-policy/1"


class CheckpointError(UserError):
    """A checkpoint is missing, not a pwl policy, or does not fit the env."""


def save_policy(path: str | Path, actor: Actor, obs_spec: dict, algo: str, config: dict | None = None,
                **extra: Any) -> None:
    """Write `policy.pt` atomically (CPU tensors, loadable with weights_only=True)."""
    state = {k: v.detach().cpu() for k, v in actor.state_dict().items()}
    blob = {"format": FORMAT, "algo": algo, "arch": actor.arch(), "actor": state, "obs_spec": dict(obs_spec),
            "config": config or {}, **extra}
    buf = io.BytesIO()
    torch.save(blob, buf)
    atomic_write_bytes(path, buf.getvalue())


_MISSING = "(not recorded)"


def _spec_diff(saved: Any, current: Any, key: str) -> list[str]:
    """The differing entries of two spec values, nested dicts (e.g. vehicle) entry by entry."""
    if isinstance(saved, dict) and isinstance(current, dict):
        return [d for k in sorted(set(saved) | set(current))
                for d in _spec_diff(saved.get(k, _MISSING), current.get(k, _MISSING), f"{key}.{k}")]
    if isinstance(saved, (int, float)) and isinstance(current, (int, float)) and not isinstance(saved, bool) \
            and not isinstance(current, bool) and abs(saved - current) <= 1e-12 * max(1.0, abs(current)):
        return []
    return [] if saved == current else [f"{key}: trained {_show(saved)}, env {_show(current)}"]


def _show(v: Any) -> str:
    return v if v is _MISSING else repr(v)


MODEL_KEY = "vehicle_model"  # the spec's record of a dynamic vehicle model (envs/config.py `vehicle_spec`)
# The spec's record of env.randomize's ranges (envs/realism.py): how the policy was trained, not what it sees
# or what its action means, so a policy trained with randomisation is evaluated without it and vice versa.
RECORD_ONLY = ("randomize",)


def check_obs_spec(saved: dict, current: dict, source: str = "checkpoint", allow_model_mismatch: bool = False) -> None:
    """Raise CheckpointError naming every entry where the two obs specs differ.

    An entry the checkpoint does not record (it predates that entry) is a difference too: the
    policy may have been trained with another value. The vehicle model is one (`vehicle_model`, absent
    for the kinematic model): a policy trained on one model is refused on another unless
    `allow_model_mismatch` (`agent.allow_model_mismatch`, a transfer study).
    """
    if not isinstance(saved, dict):
        raise CheckpointError(f"{source}: records no observation/action spec")
    saved = {k: v for k, v in saved.items() if k not in RECORD_ONLY}
    current = {k: v for k, v in current.items() if k not in RECORD_ONLY}
    if allow_model_mismatch:
        saved = {k: v for k, v in saved.items() if k != MODEL_KEY}
        current = {k: v for k, v in current.items() if k != MODEL_KEY}
    diff = [d for k in sorted(set(saved) | set(current))
            for d in _spec_diff(saved.get(k, _MISSING), current.get(k, _MISSING), k)]
    if diff:
        hint = ("; set agent.allow_model_mismatch: true to evaluate it on this model anyway"
                if any(d.startswith(MODEL_KEY) for d in diff) else "")
        raise CheckpointError(f"{source} does not match this env's observation/action spec ({'; '.join(diff)}){hint}")


def load_policy(path: str | Path, obs_spec: dict | None = None,
                allow_model_mismatch: bool = False) -> tuple[Actor, dict]:
    """Actor (eval mode, CPU) and the raw checkpoint dict; checks the obs spec if given (another vehicle
    model passes with `allow_model_mismatch`, see `check_obs_spec`)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001  (torch raises many kinds on a bad file)
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({e.__class__.__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a pwl policy checkpoint (format {FORMAT})")
    if obs_spec is not None:
        check_obs_spec(blob.get("obs_spec"), obs_spec, str(path), allow_model_mismatch)
    actor = network_from_blob(blob, "actor", str(path), obs_spec=obs_spec)
    actor.eval()
    return actor, blob


def network_from_blob(blob: dict, key: str, source: str, kind: str = "policy checkpoint",
                      obs_spec: dict | None = None) -> Actor | Critic:
    """The `Actor` (`key` "actor") or `Critic` ("critic") of a checkpoint dict with `blob["arch"]`;
    a CheckpointError naming `source` if an entry is missing or does not fit ("damaged `kind`"), if
    it takes another input size than `obs_spec`'s, or if a weight is NaN or inf (a network that would
    act or train on NaN without a word)."""
    try:
        arch = blob["arch"]
        if key == "actor" and "head" in arch:  # a classifier of the lattice's candidates (agents.candidates)
            from agents.candidates import CandidateActor

            net = CandidateActor(arch["obs_dim"], blob["obs_spec"], arch["head"]["lattice"], arch["hidden"],
                                 arch["layers"])
        elif key == "actor" and "conv" in arch:  # a 1-D convolution over the beams first (ConvActor)
            net = ConvActor(arch["obs_dim"], arch["act_dim"], arch["hidden"], arch["layers"], conv=arch["conv"])
        else:
            net = (Actor(arch["obs_dim"], arch["act_dim"], arch["hidden"], arch["layers"]) if key == "actor"
                   else Critic(arch["obs_dim"], arch["hidden"], arch["layers"]))
        net.load_state_dict(blob[key])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{source}: damaged {kind} ({e.__class__.__name__}: "
                              f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
    if obs_spec is not None and arch["obs_dim"] != obs_spec.get("obs_dim"):
        raise CheckpointError(f"{source}: the {key} takes {arch['obs_dim']} inputs, the env gives "
                              f"{obs_spec.get('obs_dim')}")
    if not all(torch.isfinite(v).all() for v in net.state_dict().values()):
        raise CheckpointError(f"{source}: the {key}'s weights contain NaN or inf")
    return net


class _TorchForward:
    """The actor's mean in float32 through torch, for one observation or a batch (as NumpyMLP is called)."""

    def __init__(self, actor: Actor):
        self.actor = actor

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.actor(torch.as_tensor(np.asarray(obs, dtype=np.float32))).numpy()


class PolicyParams(StrictModel):
    checkpoint: Optional[Path] = None
    allow_model_mismatch: bool = False  # agent.allow_model_mismatch (set by the app from the agent section)


class PolicyAgent(Agent):
    """Offsets from a trained actor: its mean (deterministic) or a sample from N(mean, exp(log_std))."""

    Params = PolicyParams
    needs_checkpoint = True

    def __init__(self, obs_spec: dict, action_dim: int, seed: int = 0, **params: Any):
        super().__init__(obs_spec, action_dim, **params)
        if self.params.checkpoint is None:
            raise CheckpointError(f"agent {self.name!r} needs agent.checkpoint (a policy.pt)")
        self.actor, self.blob = load_policy(self.params.checkpoint, obs_spec, self.params.allow_model_mismatch)
        # one observation per step: numpy is cheaper than torch (a conv1d actor: torch, it has no numpy copy)
        self.forward = _TorchForward(self.actor) if isinstance(self.actor, ConvActor) else NumpyMLP(self.actor)
        self.generator = torch.Generator().manual_seed(seed)
        self.table = getattr(self.actor, "table", None)  # a candidates head: the lattice's candidates

    name = "policy"

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        mean = self.forward(obs)
        if self.table is not None:  # the logits of the candidates: the argmax's (or a sampled one's) action
            k = int(np.argmax(mean)) if deterministic else int(torch.multinomial(
                torch.softmax(torch.from_numpy(mean).double(), 0), 1, generator=self.generator))
            return self.table.action(obs, k).astype(np.float64)
        if not deterministic:
            std = self.actor.log_std.exp()
            mean = (torch.from_numpy(mean) + std * torch.randn(mean.shape, generator=self.generator)).numpy()
        return mean.astype(np.float64)


@register("agent", "bc")
class BCAgent(PolicyAgent):
    """A Behavioral Cloning policy (stage `bc` writes it)."""

    name = "bc"


@register("agent", "ppo")
class PPOAgent(PolicyAgent):
    """A PPO policy (stage `ppo` writes it)."""

    name = "ppo"
