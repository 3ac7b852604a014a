"""PPO's model: the actor-critic (the BC actor with a state-independent log-std, and a critic of
its shape), the rollout's numpy forward, building it from a BC policy or a checkpoint, and fitting the
observation normalisation without changing what a BC actor computes. The training loop is agents/ppo.py."""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy import special
from torch import nn

from agents.networks import Actor, Critic, NumpyMLP
from agents.policy import CheckpointError, check_obs_spec, load_policy, network_from_blob

if TYPE_CHECKING:
    from agents.ppo import PPOParams


class ActorCritic(nn.Module):
    """The BC actor (mean offsets + state-independent log-std, or a classifier of the lattice's candidates:
    agents/candidates.py) and a critic of the same shape."""

    def __init__(self, actor: Actor, critic: Critic):
        super().__init__()
        self.actor, self.critic = actor, critic
        self.temperature = 1.0  # a classifier's policy: softmax(logits / temperature) (train.ppo sets it)

    def logits(self, obs: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        """A classifier's logits of its policy at `obs`: the actor's outputs / the temperature."""
        return self.actor(obs, bf16=bf16) / self.temperature

    @property
    def categorical(self) -> bool:
        """The actor's outputs are the logits of classes (a candidates head), not mean offsets."""
        return hasattr(self.actor, "table")

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal | torch.distributions.Categorical:
        """The policy at `obs`: Normal(mean offsets, exp(log_std)), or a classifier's softmax over its classes."""
        if self.categorical:
            return torch.distributions.Categorical(logits=self.logits(obs))
        out = self.actor(obs)
        return torch.distributions.Normal(out, self.actor.log_std.expand_as(out).exp())

    def get_action_and_value(self, obs: torch.Tensor, action: torch.Tensor | None = None,
                             generator: torch.Generator | None = None):
        """(action, its log-prob, the entropy, V(obs)); a classifier's action is its class index."""
        dist = self.dist(obs)
        if self.categorical:
            if action is None:
                action = torch.multinomial(dist.probs.reshape(-1, dist.probs.shape[-1]), 1,
                                           generator=generator).reshape(dist.probs.shape[:-1])
            return action, dist.log_prob(action), dist.entropy(), self.critic(obs)
        if action is None:  # sampled from our own generator: no global random state
            action = dist.loc + dist.scale * torch.randn(dist.loc.shape, generator=generator)
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(obs)


class RolloutPolicy:
    """The rollout's actions in numpy float32 (agents.networks.NumpyMLP): mean + std x noise and its
    log-prob under Normal(mean, std), the numbers of torch's `Normal` to float32 rounding
    (tests/test_ppo.py) at a fraction of torch's per-call cost on a group's few rows. The values
    are not needed to act: the critic runs once over the whole rollout afterwards (`rollout_values`).
    A frozen copy: build one per rollout."""

    def __init__(self, agent: ActorCritic):
        self.actor = NumpyMLP(agent.actor)
        with torch.no_grad():
            self.scale = agent.actor.log_std.exp().numpy().astype(np.float32)
        self.log_norm = (np.log(self.scale) + np.float32(math.log(math.sqrt(2 * math.pi)))).astype(np.float32)

    def act(self, obs: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(action, log-prob) for `obs` (n, obs_dim) with standard normal `noise` (n, act_dim)."""
        mean = self.actor(obs)
        action = mean + self.scale * noise
        logprob = -((action - mean) ** 2) / (2 * self.scale ** 2) - self.log_norm
        return action, logprob.sum(-1)


class CandidateRolloutPolicy:
    """The rollout of a classifier of the lattice's candidates (agents/candidates.py `CandidateActor`): per env a
    class drawn from softmax(logits / temperature) by the inverse of its CDF at u = Phi(noise[:, 0]) (one
    standard normal per env and step, drawn up front as the regression's noise), its log-prob, and its env
    action (the candidate's offsets from the observation, and its speed level). A frozen copy: build one per
    rollout."""

    def __init__(self, agent: ActorCritic):
        self.actor = NumpyMLP(agent.actor)
        self.table = agent.actor.table
        self.temperature = float(agent.temperature)

    def act(self, obs: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(env actions (n, act_dim), log-probs (n,), classes (n,)) for `obs` (n, obs_dim), `noise` (n, >= 1)."""
        logits = self.actor(obs).astype(np.float64) / self.temperature
        logp = logits - logits.max(axis=1, keepdims=True)
        logp -= np.log(np.exp(logp).sum(axis=1, keepdims=True))
        cdf = np.cumsum(np.exp(logp), axis=1)
        u = special.ndtr(np.asarray(noise, dtype=np.float64)[:, 0]) * cdf[:, -1]
        k = np.minimum((cdf < u[:, None]).sum(axis=1), cdf.shape[1] - 1)
        actions = np.stack([self.table.action(o, int(c)) for o, c in zip(obs, k)]).astype(np.float32)
        return actions, logp[np.arange(len(k)), k].astype(np.float32), k.astype(np.int64)


def rollout_policy(agent: ActorCritic) -> RolloutPolicy | CandidateRolloutPolicy:
    """The rollout's numpy policy of `agent` (a frozen copy of its actor)."""
    return CandidateRolloutPolicy(agent) if agent.categorical else RolloutPolicy(agent)


@torch.no_grad()
def rollout_values(agent: ActorCritic, obs: torch.Tensor) -> np.ndarray:
    """V(obs) in float32 for a (..., obs_dim) batch (one forward pass), as float64 (..., )."""
    flat = obs.reshape(-1, obs.shape[-1])
    return agent.critic(flat).double().numpy().reshape(obs.shape[:-1])


def build_agent(obs_dim: int, act_dim: int, params: PPOParams, init: Path | None, obs_spec: dict,
                allow_model_mismatch: bool = False) -> tuple[ActorCritic, dict | None]:
    """Actor from a policy checkpoint (BC) if `init`, else fresh; critic fresh, with the actor's ObsNorm.
    `allow_model_mismatch`: `init` may come from another vehicle model (agent.allow_model_mismatch)."""
    blob = None
    if init is not None:
        actor, blob = load_policy(init, obs_spec, allow_model_mismatch)  # CheckpointError if the obs spec differs
        if "conv" in blob["arch"]:
            raise CheckpointError(f"{init}: a conv1d actor (train.bc.network); PPO fine-tunes the MLP actor only")
        actor.train()
    else:
        actor = Actor(obs_dim, act_dim, params.hidden, params.layers)
    with torch.no_grad():
        actor.log_std.fill_(params.log_std_init)
    floor_obs_norm(actor, params.obs_std_floor)
    critic = Critic(obs_dim, actor.hidden, actor.layers)
    critic.norm.load_state_dict(actor.norm.state_dict())
    return ActorCritic(actor, critic), blob


def agent_from_checkpoint(blob: dict, obs_spec: dict, source: str = "PPO checkpoint") -> ActorCritic:
    """The actor and critic of a training checkpoint (`load_checkpoint`), checked against this env's
    obs spec; CheckpointError if an entry is missing or damaged or a weight is not finite."""
    check_obs_spec(blob.get("obs_spec"), obs_spec, source)
    actor, critic = (network_from_blob(blob, key, source, "PPO checkpoint", obs_spec) for key in ("actor", "critic"))
    return ActorCritic(actor, critic)


@torch.no_grad()
def renormalise(actor: Actor, mean: torch.Tensor, std: torch.Tensor) -> None:
    """Set the actor's ObsNorm to (mean, std) and change its first layer so it computes the same function.

    W (x - m) / s + b = W' (x - m') / s' + b'  with  W' = W s'/s,  b' = b + W (m' - m) / s.
    """
    m, s = actor.norm.mean.clone(), actor.norm.std.clone()
    mean, std = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)
    first = actor.net[0]
    first.bias.add_(first.weight @ ((mean - m) / s))
    first.weight.mul_((std / s).unsqueeze(0))
    actor.norm.mean.copy_(mean)
    actor.norm.std.copy_(std)


def floor_obs_norm(actor: Actor, floor: float) -> None:
    """Raise ObsNorm stds below `floor` to it, keeping the actor's function (`renormalise`).

    BC demonstrations keep the car within millimetres of the raceline, so entries such as the first
    horizon point have a std of ~1e-3 m: a 0.3 m nudge then reads as hundreds of sigmas for the
    fresh critic, which shares these statistics.
    """
    if floor > 0:
        renormalise(actor, actor.norm.mean, actor.norm.std.clamp(min=floor))


def fit_obs_norm(envs, agent: ActorCritic, first_obs: np.ndarray, steps: int, sampler: torch.Generator,
                 floor: float = 0.0, keep_function: bool = False) -> int:
    """Fix ObsNorm (actor and critic) to the statistics of `steps` steps of the initial policy.

    From scratch the fresh actor simply gets the statistics; a BC actor is `renormalise`d (same actions).
    """
    seen, count, nxt = [first_obs], 0, first_obs
    policy = rollout_policy(agent)
    while count < steps:
        action, *_ = policy.act(nxt, torch.randn((len(nxt), agent.actor.act_dim), generator=sampler).numpy())
        nxt, _, _, _, _ = envs.step(action)
        seen.append(nxt)
        count += len(nxt)
    data = np.concatenate(seen)
    mean, std = data.mean(0), np.maximum(data.std(0), max(floor, 1e-3))
    if keep_function:
        renormalise(agent.actor, mean, std)
    else:
        agent.actor.norm.set(mean, std)
    agent.critic.norm.load_state_dict(agent.actor.norm.state_dict())
    return count
