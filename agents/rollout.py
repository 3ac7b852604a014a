"""PPO's rollout storage and its bookkeeping: `RolloutBuffer` (SB3's is the model), GAE, episode ends.

gymnasium 1.x vector envs auto-reset on the step *after* an episode ends (NEXT_STEP mode): that
reset step ignores the action and is not a transition. The buffer stores it with `valid = False`
and leaves it out of the batch; the observation it was taken from is the episode's final
observation, so its value is V(s_final), which a truncation bootstraps from (`compute_gae`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_value: np.ndarray, terminated: np.ndarray,
                truncated: np.ndarray, valid: np.ndarray, gamma: float, lam: float,
                ) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns (T, N) for a NEXT_STEP-autoreset rollout.

    Step t moved from obs[t] to the obs of step t+1 (`next_value` after the last step). When step
    t ended its episode, the obs it returned is the episode's final observation and step t+1 is
    the reset step (`valid[t+1] = False`): no transition, advantage 0. So the value after a done
    step is V(s_final): kept on truncation (the episode could have gone on), 0 on termination.
    Nothing propagates across an episode boundary.
    """
    T = len(rewards)
    adv = np.zeros_like(rewards, dtype=np.float64)
    last = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in reversed(range(T)):
        nxt = values[t + 1] if t + 1 < T else next_value
        nxt = np.where(terminated[t], 0.0, nxt)
        delta = rewards[t] + gamma * nxt - values[t]
        done = terminated[t] | truncated[t]
        last = np.where(done, delta, delta + gamma * lam * last)
        last = np.where(valid[t], last, 0.0)
        adv[t] = last
    returns = adv + values
    return adv, returns


def episode_ends(term: np.ndarray, trunc: np.ndarray, infos: dict, valid: np.ndarray,
                 bootstrap_on_lap: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(terminated, truncated) for GAE: only real transitions; a completed lap counts as a truncation.

    A lap could be driven on, and where it ends depends on the random start, which the
    observation does not contain: a value that drops to 0 there cannot be predicted (Pardo et al.
    2018), so it is bootstrapped like a time limit. Collisions stay terminal.
    """
    lap = term & np.asarray(infos.get("lap_completed", np.zeros_like(term)), dtype=bool)
    if not bootstrap_on_lap:
        lap = np.zeros_like(term)
    return term & ~lap & valid, (trunc | lap) & valid


@dataclass
class Batch:
    """The valid transitions of one rollout, flattened (what the PPO update trains on)."""

    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    values: torch.Tensor

    def __len__(self) -> int:
        return len(self.obs)


class RolloutBuffer:
    """(T, N) arrays of one rollout; `valid` is False on NEXT_STEP reset steps.

    `add_action` / `add_result` store one step of a group of envs (groups step on their own,
    agents/vector.py), `set_values` the critic's values after the rollout;
    `compute_returns_and_advantage` runs GAE; `batch` returns the valid transitions. Rewards are
    stored scaled (`reward_scale`), only for valid steps.
    """

    def __init__(self, num_steps: int, num_envs: int, obs_dim: int, act_dim: int, reward_scale: float = 1.0,
                 bootstrap_on_lap: bool = True):
        T, N = num_steps, num_envs
        self.num_steps, self.num_envs = T, N
        self.reward_scale, self.bootstrap_on_lap = reward_scale, bootstrap_on_lap
        self.obs = torch.zeros((T, N, obs_dim))
        self.actions = torch.zeros((T, N, act_dim))
        self.logprobs = torch.zeros((T, N))
        self.rewards = np.zeros((T, N))
        self.values = np.zeros((T, N))
        self.terminated = np.zeros((T, N), dtype=bool)
        self.truncated = np.zeros((T, N), dtype=bool)
        self.valid = np.zeros((T, N), dtype=bool)
        self.advantages = np.zeros((T, N))
        self.returns = np.zeros((T, N))

    def add_action(self, step: int, lo: int, obs: np.ndarray, action: np.ndarray, logprob: np.ndarray,
                   valid: np.ndarray) -> None:
        """Store what envs lo.. did at step `step`: taken from `obs` (valid where not a reset step)."""
        hi = lo + len(obs)
        self.obs[step, lo:hi] = torch.from_numpy(obs)
        self.actions[step, lo:hi] = torch.from_numpy(action)
        self.logprobs[step, lo:hi] = torch.from_numpy(logprob)
        self.valid[step, lo:hi] = valid

    def add_result(self, step: int, lo: int, reward: np.ndarray, term: np.ndarray, trunc: np.ndarray,
                   infos: dict) -> None:
        """Store what envs lo.. returned for step `step` (after `add_action`)."""
        hi = lo + len(reward)
        valid = self.valid[step, lo:hi]
        self.rewards[step, lo:hi] = np.where(valid, reward, 0.0) * self.reward_scale
        self.terminated[step, lo:hi], self.truncated[step, lo:hi] = episode_ends(
            term, trunc, infos, valid, self.bootstrap_on_lap)

    def set_values(self, values: np.ndarray) -> None:
        """V(obs) of every stored step, (T, N): computed after the rollout in one batch (the
        rollout's actions need only the actor)."""
        self.values = np.asarray(values, dtype=np.float64).reshape(self.num_steps, self.num_envs)

    def compute_returns_and_advantage(self, next_value: np.ndarray, gamma: float, lam: float) -> None:
        self.advantages, self.returns = compute_gae(self.rewards, self.values, next_value, self.terminated,
                                                    self.truncated, self.valid, gamma, lam)

    def batch(self) -> Batch:
        keep = np.flatnonzero(self.valid.reshape(-1))
        return Batch(obs=_flat(self.obs, keep), actions=_flat(self.actions, keep),
                     logprobs=_flat(self.logprobs, keep), advantages=_flat(self.advantages, keep),
                     returns=_flat(self.returns, keep), values=_flat(self.values, keep))


def _flat(a, keep: np.ndarray) -> torch.Tensor:
    """Rows `keep` of a (T, N[, D]) array or tensor, flattened to (K[, D]) float32."""
    t = torch.as_tensor(a.reshape(a.shape[0] * a.shape[1], -1)[keep], dtype=torch.float32)
    return t.squeeze(-1) if a.ndim == 2 else t


class EpisodeTracker:
    """Raw (unscaled) returns and lengths per env; the episodes finished since the last `pop`, in
    (step, env) order whatever order the groups of envs reported them in."""

    def __init__(self, num_envs: int):
        self.ret = np.zeros(num_envs)
        self.len = np.zeros(num_envs, dtype=np.int64)
        self.finished: list[tuple[tuple[int, int], dict[str, Any]]] = []

    def step(self, rewards: np.ndarray, valid: np.ndarray, done: np.ndarray, infos: dict, lo: int = 0,
             step: int = 0) -> None:
        """Envs lo..lo+len(rewards)-1 took rollout step `step`."""
        hi = lo + len(rewards)
        self.ret[lo:hi] += np.where(valid, rewards, 0.0)
        self.len[lo:hi] += valid
        stats, mask = infos.get("episode_stats", {}), infos.get("_episode_stats", np.zeros(len(done), bool))
        for i in np.flatnonzero(done & valid):
            ep = {"return": float(self.ret[lo + i]), "length": int(self.len[lo + i])}
            if mask[i]:
                ep.update({k: v[i] for k, v in stats.items() if not k.startswith("_")})
            self.finished.append(((step, lo + i), ep))
            self.ret[lo + i], self.len[lo + i] = 0.0, 0

    def pop(self) -> list[dict[str, Any]]:
        out, self.finished = sorted(self.finished, key=lambda item: item[0]), []
        return [ep for _, ep in out]
