"""PPO's rollout: one group of envs acting and stepping (`GroupRollout`, `run_group`,
`lockstep_rollout`), the storage (`RolloutBuffer`, SB3's is the model), GAE and episode ends.

A rollout is run group by group: a group's actions come from one forward pass over its own
observations, with noise drawn up front per (step, env), so each env's trajectory depends only on
its own group. `run_group` runs a group's whole rollout where its envs live (a vector-env worker,
agents/vector.py `BatchedVectorEnv.map_groups`): no round trip to the trainer per step.
`lockstep_rollout` runs the same groups in the trainer's process over any vector env, one step of
all envs at a time; the two give the same numbers.

gymnasium 1.x vector envs auto-reset on the step *after* an episode ends (NEXT_STEP mode): that
reset step ignores the action and is not a transition. The buffer stores it with `valid = False`
and leaves it out of the batch; the observation it was taken from is the episode's final
observation, so its value is V(s_final), which a truncation bootstraps from (`compute_gae`).

A resumed run continues the episodes in progress at the checkpoint (`EpisodeJournal`,
`replay_episodes`): per env, how its current episode began (the reset's seed, or the env's
`np_random` state just before an unseeded reset) and the actions since, as passed to `env.step`;
the simulator is deterministic, so replaying them rebuilds the episode exactly.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Optional, Protocol

import numpy as np
import torch

from agents.vector import env_rng_states, rng_state, set_env_rng_states, slice_infos, step_ended_infos


class Policy(Protocol):
    def act(self, obs: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, ...]:
        """(actions, log-probs) of (n, obs_dim) float32 observations with standard normal noise (n, act_dim);
        a policy over classes (agents/ppo_model.py `CandidateRolloutPolicy`) adds the classes drawn, (n,) int."""


# what the trainer reads of the infos of a step that ended an episode (RolloutBuffer: laps are
# bootstrapped; EpisodeTracker: the episode's stats); the rest (final observations, reward terms...)
# is not kept: pickling it back from a worker cost ~15 ms per rollout
ENDED_INFO_KEYS = ("lap_completed", "_lap_completed", "episode_stats", "_episode_stats")


@dataclass
class GroupRollout:
    """What one group of n envs did over a rollout of T steps: (T, n) arrays filled step by step
    (`act`, then `record`), the infos of the steps that ended an episode, and where it left off."""

    obs: np.ndarray  # (T, n, obs_dim) float32: what each step acted on
    actions: np.ndarray  # (T, n, act_dim) float32
    logprobs: np.ndarray  # (T, n) float32
    valid: np.ndarray  # (T, n): False on a NEXT_STEP reset step
    rewards: np.ndarray  # (T, n) float64, raw
    terminated: np.ndarray  # (T, n), as the envs returned them
    truncated: np.ndarray
    next_obs: np.ndarray  # (n, obs_dim) float32: the observations after the last step
    autoreset: np.ndarray  # (n,): the next step of that env is a reset step
    ends: dict[int, dict] = field(default_factory=dict)  # step -> the ENDED_INFO_KEYS of that step's infos
    steps: int = 0  # steps done (fewer than T if stopped)
    env_s: float = 0.0  # seconds in the envs' step
    # (step, env of the group) -> that env's np_random state just before the reset of that step (EpisodeJournal)
    reset_rngs: dict[tuple[int, int], dict] = field(default_factory=dict)
    rngs: Optional[list[dict]] = None  # the envs' np_random states after the last step (a whole rollout only)
    choices: Optional[np.ndarray] = None  # (T, n) int64: the classes drawn, for a policy over classes

    @classmethod
    def start(cls, obs: np.ndarray, autoreset: np.ndarray, num_steps: int, act_dim: int) -> "GroupRollout":
        n, T = len(obs), num_steps
        return cls(obs=np.zeros((T, n, obs.shape[-1]), np.float32), actions=np.zeros((T, n, act_dim), np.float32),
                   logprobs=np.zeros((T, n), np.float32), valid=np.zeros((T, n), bool), rewards=np.zeros((T, n)),
                   terminated=np.zeros((T, n), bool), truncated=np.zeros((T, n), bool),
                   next_obs=np.array(obs, dtype=np.float32), autoreset=np.array(autoreset, dtype=bool))

    def act(self, policy: Policy, noise: np.ndarray) -> np.ndarray:
        """The actions of the next step (stored with the observations they were taken from)."""
        t = self.steps
        action, logprob, *choice = policy.act(self.next_obs, noise)
        self.obs[t], self.actions[t], self.logprobs[t] = self.next_obs, action, logprob
        if choice:
            if self.choices is None:
                self.choices = np.zeros(self.logprobs.shape, np.int64)
            self.choices[t] = choice[0]
        self.valid[t] = ~self.autoreset  # a reset step is no transition
        return action

    def record(self, obs, reward, term, trunc, infos: dict) -> bool:
        """What the envs returned for the step `act` started; whether an env's episode ended (its
        next step is a reset step)."""
        t = self.steps
        self.rewards[t], self.terminated[t], self.truncated[t] = reward, term, trunc
        self.autoreset = np.array(term, dtype=bool) | trunc
        ended = bool(self.autoreset.any())
        if ended:
            self.ends[t] = {k: infos[k] for k in ENDED_INFO_KEYS if k in infos}
        self.next_obs = np.array(obs, dtype=np.float32)
        self.steps += 1
        return ended

    def note_resets(self, generators: Sequence[np.random.Generator]) -> None:
        """Before the next step: the np_random states of the envs that step resets (`generators`: the group's)."""
        for j in np.flatnonzero(self.autoreset):
            self.reset_rngs[self.steps, int(j)] = rng_state(generators[j])


def run_group(envs, stop: Callable[[], bool], policy: Policy, noise: np.ndarray, obs: np.ndarray,
              autoreset: np.ndarray) -> GroupRollout:
    """A group's rollout of len(noise) steps on its own vector env (agents/vector.py SyncVectorEnv),
    where the envs live: `lockstep_rollout` of that one group; `stop()` ends it early (Ctrl-C in the trainer)."""
    (roll,), roll_env_s = lockstep_rollout(envs, [(0, len(obs))], policy, noise, obs, autoreset, stop)
    roll.env_s = roll_env_s
    return roll


def lockstep_rollout(envs, groups: Sequence[tuple[int, int]], policy: Policy, noise: np.ndarray, obs: np.ndarray,
                     autoreset: np.ndarray, stop: Callable[[], bool]) -> tuple[list[GroupRollout], float]:
    """The rollouts of the `groups` of a vector env that steps all its envs at once (sync, async, or
    one group's SyncVectorEnv in a worker): each step, every group's actions, then one step of all
    envs. (rollouts, seconds in the envs' step)."""
    rolls = [GroupRollout.start(obs[lo:hi], autoreset[lo:hi], len(noise), noise.shape[-1]) for lo, hi in groups]
    env_s, resetting = 0.0, bool(np.any(autoreset))
    for t in range(len(noise)):
        if stop():
            break
        if resetting:  # the journal's episode starts (at episode ends only: no cost on other steps)
            generators = envs.get_attr("np_random")
            for roll, (lo, hi) in zip(rolls, groups):
                roll.note_resets(generators[lo:hi])
        actions = np.concatenate([roll.act(policy, noise[t, lo:hi]) for roll, (lo, hi) in zip(rolls, groups)])
        t0 = time.perf_counter()
        o, r, te, tr, infos = step_ended_infos(envs, actions)
        env_s += time.perf_counter() - t0
        resetting = False
        for roll, (lo, hi) in zip(rolls, groups):
            resetting |= roll.record(o[lo:hi], r[lo:hi], te[lo:hi], tr[lo:hi], slice_infos(infos, lo, hi))
    if all(roll.steps == len(noise) for roll in rolls):
        states = env_rng_states(envs)
        for roll, (lo, hi) in zip(rolls, groups):
            roll.rngs = states[lo:hi]
    return rolls, env_s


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
    choices: Optional[torch.Tensor] = None  # (K,) int64: the classes drawn (a policy over classes), else None

    def __len__(self) -> int:
        return len(self.obs)


class RolloutBuffer:
    """(T, N) arrays of one rollout; `valid` is False on NEXT_STEP reset steps.

    `add_group` stores a group's `GroupRollout`, `set_values` the critic's values after the rollout;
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
        self.choices: Optional[torch.Tensor] = None  # (T, N) int64, from rollouts of a policy over classes

    def add_group(self, lo: int, roll: GroupRollout) -> None:
        """Store the rollout of envs lo..lo+n-1; rewards scaled, only on valid steps."""
        hi = lo + roll.valid.shape[1]
        self.obs[:, lo:hi] = torch.from_numpy(roll.obs)
        self.actions[:, lo:hi] = torch.from_numpy(roll.actions)
        self.logprobs[:, lo:hi] = torch.from_numpy(roll.logprobs)
        if roll.choices is not None:
            if self.choices is None:
                self.choices = torch.zeros((self.num_steps, self.num_envs), dtype=torch.int64)
            self.choices[:, lo:hi] = torch.from_numpy(roll.choices)
        self.valid[:, lo:hi] = valid = roll.valid
        self.rewards[:, lo:hi] = np.where(valid, roll.rewards, 0.0) * self.reward_scale
        lap = np.zeros_like(valid)
        for t, infos in roll.ends.items():
            lap[t] = np.asarray(infos.get("lap_completed", False), dtype=bool)
        self.terminated[:, lo:hi], self.truncated[:, lo:hi] = episode_ends(
            roll.terminated, roll.truncated, {"lap_completed": lap}, valid, self.bootstrap_on_lap)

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
                     returns=_flat(self.returns, keep), values=_flat(self.values, keep),
                     choices=None if self.choices is None else self.choices.reshape(-1)[torch.from_numpy(keep)])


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

    def add_group(self, lo: int, roll: GroupRollout) -> None:
        """The steps of a group's rollout (envs lo..)."""
        for t in range(roll.steps):
            done = roll.terminated[t] | roll.truncated[t]
            self.step(roll.rewards[t], roll.valid[t], done, roll.ends.get(t, {}), lo, t)

    def pop(self) -> list[dict[str, Any]]:
        out, self.finished = sorted(self.finished, key=lambda item: item[0]), []
        return [ep for _, ep in out]

    def state(self) -> dict:
        """The running sums of the episodes in progress (a checkpoint's; nothing is pending after `pop`)."""
        return {"return": torch.from_numpy(self.ret.copy()), "length": torch.from_numpy(self.len.copy())}

    def load(self, state: dict) -> None:
        ret, length = np.asarray(state["return"], dtype=np.float64), np.asarray(state["length"], dtype=np.int64)
        if ret.shape != self.ret.shape or length.shape != self.len.shape:
            raise ValueError(f"episode sums of {len(ret)} envs for {len(self.ret)}")
        self.ret, self.len, self.finished = ret.copy(), length.copy(), []


# ---------------------------------------------------------------------------------------------------- resume


class EpisodeJournal:
    """Per env, what rebuilds its episode in progress (`replay_episodes`): how it began (`starts[i]`:
    {"seed": s} for a seeded reset, {"rng": state} with the env's np_random state just before an
    unseeded one) and the actions since (`actions[i]`, (k, act_dim) as passed to env.step). Kept
    from the rollouts' arrays after each rollout: nothing is added to a step."""

    def __init__(self, num_envs: int, act_dim: int, dtype=np.float32):
        self.starts: list[dict] = [{} for _ in range(num_envs)]
        self.act_dim, self.dtype = act_dim, np.dtype(dtype)
        self._chunks: list[list[np.ndarray]] = [[] for _ in range(num_envs)]

    def began(self, i: int, start: dict) -> None:
        """Env i reset (`start`: {"seed": s} or {"rng": np_random state before the reset})."""
        self.starts[i], self._chunks[i] = dict(start), []

    def add_group(self, lo: int, roll: GroupRollout) -> None:
        """A whole rollout of envs lo..: each env's actions since its last reset step (NEXT_STEP: the
        reset step's action is ignored, and `roll.reset_rngs` holds the state that reset began from)."""
        for j in range(roll.valid.shape[1]):
            resets = np.flatnonzero(~roll.valid[:roll.steps, j])
            if len(resets):
                t = int(resets[-1])
                self.began(lo + j, {"rng": roll.reset_rngs[t, j]})
                first = t + 1
            else:
                first = 0
            if first < roll.steps:
                self._chunks[lo + j].append(np.array(roll.actions[first:roll.steps, j], dtype=self.dtype))

    def actions(self, i: int) -> np.ndarray:
        chunks = self._chunks[i]
        if len(chunks) != 1:
            self._chunks[i] = chunks = [np.concatenate(chunks) if chunks else np.zeros((0, self.act_dim), self.dtype)]
        return chunks[0]

    def state(self) -> list[dict]:
        """Per env {"seed", "rng", "actions"} (a tensor): what a checkpoint (weights_only) can hold."""
        return [{"seed": start.get("seed"), "rng": start.get("rng"), "actions": torch.from_numpy(self.actions(i))}
                for i, start in enumerate(self.starts)]

    @classmethod
    def from_state(cls, state: list[dict], act_dim: int) -> "EpisodeJournal":
        actions = [np.asarray(entry["actions"]) for entry in state]
        dtype = actions[0].dtype if actions else np.float32
        journal = cls(len(state), act_dim, dtype)
        for i, (entry, acts) in enumerate(zip(state, actions)):
            if acts.ndim != 2 or acts.shape[1] != act_dim:
                raise ValueError(f"env {i}: actions of shape {tuple(acts.shape)}, not (k, {act_dim})")
            if (entry.get("seed") is None) == (entry.get("rng") is None):
                raise ValueError(f"env {i}: an episode start needs a seed or an RNG state")
            journal.began(i, {"seed": entry["seed"]} if entry.get("seed") is not None else {"rng": entry["rng"]})
            journal._chunks[i] = [acts.astype(journal.dtype, copy=True)]
        return journal


class ReplayError(Exception):
    """An episode replayed from the journal is not the one checkpointed (the env is not deterministic
    given its np_random state and the actions, or it changed since)."""


def replay_episodes(envs, journal: EpisodeJournal, next_obs: np.ndarray, autoreset: np.ndarray) -> None:
    """Rebuild every env's episode in progress on fresh `envs`: each env resets as its episode began
    (seed, or np_random state) and takes the journal's actions, all envs in lockstep, aligned on
    their last action (an env with a shorter episode first steps a throwaway episode and is reset
    with `reset_mask` when its turn comes). The vector env's NEXT_STEP state comes out as it was (an
    env whose episode ended on the last step resets on the next one). ReplayError unless the
    observations are `next_obs` bit for bit and the ends `autoreset`. The caller then restores the
    np_random states of the checkpoint."""
    n = envs.num_envs
    actions = [journal.actions(i) for i in range(n)]
    lengths = np.array([len(a) for a in actions])
    L = int(lengths.max()) if n else 0
    begin = L - lengths
    space = envs.single_action_space
    idle = np.clip(np.zeros(space.shape), space.low, space.high).astype(journal.dtype)  # a throwaway episode's
    obs, ended = None, np.zeros(n, dtype=bool)
    for k in range(L + 1):
        starting = begin == k
        if k == 0 or starting.any():
            rngs = {i: journal.starts[i]["rng"] for i in np.flatnonzero(starting) if "rng" in journal.starts[i]}
            if rngs:
                states = env_rng_states(envs)
                set_env_rng_states(envs, [rngs.get(i, st) for i, st in enumerate(states)])
            seeds = [journal.starts[i].get("seed") if starting[i] else None for i in range(n)]
            obs, _ = envs.reset(seed=seeds, options=None if k == 0 else {"reset_mask": starting})
        if k == L:
            break
        act = np.tile(idle, (n, 1))
        live = np.flatnonzero(begin <= k)
        for i in live:
            act[i] = actions[i][k - begin[i]]
        obs, _, term, trunc, _ = step_ended_infos(envs, act)
        done = np.asarray(term, dtype=bool) | trunc
        early = [int(i) for i in live if done[i] and k < L - 1]
        if early:
            i = early[0]
            raise ReplayError(f"env {i}: the replayed episode ended after {k - begin[i] + 1} of the "
                              f"{lengths[i]} actions it took before the checkpoint")
        ended = np.where(lengths > 0, done, False)
    obs = np.asarray(obs, dtype=np.float32)
    for i in range(n):
        if obs[i].tobytes() != np.asarray(next_obs[i], dtype=np.float32).tobytes():
            raise ReplayError(f"env {i}: the replayed episode ({lengths[i]} actions) does not end in the "
                              "checkpoint's observation")
        if bool(ended[i]) != bool(autoreset[i]):
            raise ReplayError(f"env {i}: the replayed episode {'ended' if ended[i] else 'did not end'} on its "
                              "last action, unlike before the checkpoint")
