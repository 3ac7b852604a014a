"""Stage `ppo`: PPO (paper eq. 6) bends the horizon path around static obstacles, bootstrapped by BC.

CleanRL's ppo_continuous_action, read top to bottom: a Gaussian actor (the BC `Actor`: 4 x 256 tanh,
state-independent log-std) and a 4 x 256 tanh critic; rollouts from a gymnasium vector env; GAE;
the clipped surrogate and clipped value loss. pwl adds what the paper's setting needs:

- the actor starts from a BC checkpoint (`agent.init`, or the `bc` stage earlier in the run) with a
  small log-std so the BC behaviour survives, and an optional critic warm-up (value-only updates
  for the first K rollouts) so the first policy gradients use a sensible baseline;
- gymnasium 1.x vector envs auto-reset on the step *after* an episode ends (NEXT_STEP mode): that
  reset step is not a transition and is dropped from the batch, and the observation it starts from
  is the episode's final observation, so a time-limit truncation bootstraps with V(s_final);
- a completed lap is bootstrapped like a time limit too (`bootstrap_on_lap`): the car could drive
  on, and where the lap ends depends on the random start, which the observation does not contain,
  so a value that drops to 0 there is one the critic cannot predict (Pardo et al. 2018);
- checkpoints every N updates and on Ctrl-C (model, optimiser, RNG states, counters), and
  `train.ppo.resume: true` continues a run, appending to train.csv without gaps or duplicates.

The budget `total_steps` is counted in planning steps (one env step = 0.1 s of simulation).
"""
from __future__ import annotations

import io
import math
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Optional

import gymnasium as gym
import numpy as np
import pydantic
import torch
from torch import nn
from tqdm import tqdm

from agents.networks import Actor, Critic
from agents.policy import CheckpointError, load_policy, save_policy
from pwl.core.interfaces import StrictModel
from pwl.core.results import CsvLog, atomic_write_bytes

TRAIN_COLUMNS = ["global_step", "episodic_return", "episodic_length", "lap_rate", "collision_rate", "policy_loss",
                 "value_loss", "entropy", "approx_kl", "clipfrac", "sps", "wall_time_s",
                 # pwl's extras, after the stable CleanRL-style names
                 "update", "episodes", "lap_time_s", "mean_abs_offset_m", "log_std", "explained_variance",
                 "learning_rate"]
CHECKPOINT_FORMAT = "pwl-ppo-train/1"
CHECKPOINT_NAME = "ppo_checkpoint.pt"


class PPOParams(StrictModel):
    """`train.ppo` of an experiment (CleanRL names where CleanRL has the knob)."""

    total_steps: int = pydantic.Field(500_000, ge=1)  # planning steps (paper: 10M sim steps = 1M)
    num_envs: int = pydantic.Field(8, ge=1)  # parallel envs in the vector env
    num_steps: int = pydantic.Field(256, ge=1)  # steps per env per rollout
    num_minibatches: int = pydantic.Field(4, ge=1)
    update_epochs: int = pydantic.Field(10, ge=1)
    learning_rate: float = pydantic.Field(3e-4, gt=0)
    anneal_lr: bool = True  # linearly to 0 over the budget
    gamma: float = pydantic.Field(0.99, gt=0, le=1)
    gae_lambda: float = pydantic.Field(0.95, ge=0, le=1)
    clip_coef: float = pydantic.Field(0.2, gt=0)
    clip_vloss: bool = True
    norm_adv: bool = True
    ent_coef: float = 0.0
    vf_coef: float = pydantic.Field(0.5, ge=0)
    max_grad_norm: float = pydantic.Field(0.5, gt=0)
    target_kl: Optional[float] = pydantic.Field(None, gt=0)  # stop an update's epochs early above this
    log_std_init: float = -1.6  # initial log-std of every offset (std 0.2 m); small keeps BC's behaviour
    critic_warmup: int = pydantic.Field(0, ge=0)  # rollouts of value-only updates before the actor moves
    reward_scale: float = pydantic.Field(0.01, gt=0)  # rewards x this for the losses (returns logged raw)
    bootstrap_on_lap: bool = True  # a completed lap ends the episode like a time limit, see `episode_ends`
    obs_norm_steps: int = pydantic.Field(4096, ge=0)  # from scratch: steps whose obs set the ObsNorm
    obs_std_floor: float = pydantic.Field(0.1, ge=0)  # ObsNorm std floor (obs are metres), see floor_obs_norm
    refit_obs_norm: bool = False  # BC init: refit ObsNorm on obs_norm_steps steps (actor function kept)
    hidden: int = pydantic.Field(256, ge=1)  # from scratch only (a BC actor keeps its architecture)
    layers: int = pydantic.Field(4, ge=1)
    vector: Literal["sync", "async"] = "sync"  # async pays off only when an env step >> 100 us of IPC
    checkpoint_every: int = pydantic.Field(10, ge=1)  # updates between checkpoints
    resume: bool = False  # continue from results/<name>/ppo_checkpoint.pt
    progress_bar: bool = True
    torch_threads: int = pydantic.Field(1, ge=1)


# ---------------------------------------------------------------------------------------------------- env


def make_vector_env(env_fns: list[Callable[[], gym.Env]], vector: str = "sync") -> gym.vector.VectorEnv:
    """Sync or async vector env in gymnasium's default NEXT_STEP autoreset mode (handled by `train`)."""
    if vector == "async":
        return gym.vector.AsyncVectorEnv(env_fns, context="spawn")
    return gym.vector.SyncVectorEnv(env_fns)


# ---------------------------------------------------------------------------------------------------- agent


class ActorCritic(nn.Module):
    """The BC actor (mean offsets + state-independent log-std) and a critic of the same shape."""

    def __init__(self, actor: Actor, critic: Critic):
        super().__init__()
        self.actor, self.critic = actor, critic

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs)

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor(obs)
        return torch.distributions.Normal(mean, self.actor.log_std.expand_as(mean).exp())

    def get_action_and_value(self, obs: torch.Tensor, action: torch.Tensor | None = None,
                             generator: torch.Generator | None = None):
        dist = self.dist(obs)
        if action is None:  # sampled from our own generator: no global random state
            action = dist.loc + dist.scale * torch.randn(dist.loc.shape, generator=generator)
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(obs)


def build_agent(obs_dim: int, act_dim: int, params: PPOParams, init: Path | None, obs_spec: dict,
                ) -> tuple[ActorCritic, dict | None]:
    """Actor from a policy checkpoint (BC) if `init`, else fresh; critic fresh, with the actor's ObsNorm."""
    blob = None
    if init is not None:
        actor, blob = load_policy(init, obs_spec)  # CheckpointError if the obs spec differs
        actor.train()
    else:
        actor = Actor(obs_dim, act_dim, params.hidden, params.layers)
    with torch.no_grad():
        actor.log_std.fill_(params.log_std_init)
    floor_obs_norm(actor, params.obs_std_floor)
    critic = Critic(obs_dim, actor.hidden, actor.layers)
    critic.norm.load_state_dict(actor.norm.state_dict())
    return ActorCritic(actor, critic), blob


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


# ---------------------------------------------------------------------------------------------------- GAE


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


# ---------------------------------------------------------------------------------------------------- rollout


def episode_ends(term: np.ndarray, trunc: np.ndarray, infos: dict, valid: np.ndarray,
                 bootstrap_on_lap: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(terminated, truncated) for GAE: only real transitions; a completed lap counts as a truncation."""
    lap = term & np.asarray(infos.get("lap_completed", np.zeros_like(term)), dtype=bool)
    if not bootstrap_on_lap:
        lap = np.zeros_like(term)
    return term & ~lap & valid, (trunc | lap) & valid


class EpisodeTracker:
    """Raw (unscaled) returns and lengths per env; the episodes finished since the last `pop`."""

    def __init__(self, num_envs: int):
        self.ret = np.zeros(num_envs)
        self.len = np.zeros(num_envs, dtype=np.int64)
        self.finished: list[dict[str, Any]] = []

    def step(self, rewards: np.ndarray, valid: np.ndarray, done: np.ndarray, infos: dict) -> None:
        self.ret += np.where(valid, rewards, 0.0)
        self.len += valid
        stats, mask = infos.get("episode_stats", {}), infos.get("_episode_stats", np.zeros(len(done), bool))
        for i in np.flatnonzero(done & valid):
            ep = {"return": float(self.ret[i]), "length": int(self.len[i])}
            if mask[i]:
                ep.update({k: v[i] for k, v in stats.items() if not k.startswith("_")})
            self.finished.append(ep)
            self.ret[i], self.len[i] = 0.0, 0

    def pop(self) -> list[dict[str, Any]]:
        out, self.finished = self.finished, []
        return out


class Stop(Exception):
    """Ctrl-C arrived: leave the rollout, checkpoint the model as at the last update, exit."""


class Interrupts:
    """First Ctrl-C asks to stop at the next safe point (checkpoint written); a second one aborts."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self) -> "Interrupts":
        if threading_is_main():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nppo: Ctrl-C, writing a checkpoint and stopping (Ctrl-C again to abort)", flush=True)

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def threading_is_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


# ---------------------------------------------------------------------------------------------------- checkpoints


def _env_rng_states(envs: gym.vector.VectorEnv) -> list[dict]:
    return [g.bit_generator.state for g in envs.get_attr("np_random")]


def _set_env_rng_states(envs: gym.vector.VectorEnv, states: list[dict]) -> None:
    gens = []
    for st in states:
        bitgen = getattr(np.random, st["bit_generator"])()
        bitgen.state = st
        gens.append(np.random.Generator(bitgen))
    envs.set_attr("np_random", gens)


def save_checkpoint(path: Path, agent: ActorCritic, optimizer: torch.optim.Optimizer, state: dict) -> None:
    """Everything needed to continue: weights, Adam moments, RNG states, counters (atomic)."""
    blob = {"format": CHECKPOINT_FORMAT, "actor": agent.actor.state_dict(), "critic": agent.critic.state_dict(),
            "arch": agent.actor.arch(), "optimizer": optimizer.state_dict(), **state}
    buf = io.BytesIO()
    torch.save(blob, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a readable PPO checkpoint ({e.__class__.__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a pwl PPO training checkpoint ({CHECKPOINT_FORMAT})")
    return blob


# ---------------------------------------------------------------------------------------------------- training


def _mean(xs) -> float:
    xs = [float(x) for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(xs)) if xs else math.nan


def train(exp, ctx, params: PPOParams | None = None, env_fns: list[Callable[[], gym.Env]] | None = None,
          on_update: Callable[[int, ActorCritic], None] | None = None) -> Path:
    """Run PPO for `exp`; returns the path of the final policy.pt.

    `env_fns` replaces the experiment's env (tests use a toy task; an env must have `obs_spec`);
    `on_update(update, agent)` is called after every update's train.csv row.
    """
    p = params or PPOParams(**exp.stage_params("ppo"))
    torch.set_num_threads(p.torch_threads)
    out = Path(ctx.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, csv_path, policy_path = out / CHECKPOINT_NAME, out / "train.csv", out / "policy.pt"

    # ---- seeding: one seed -> env seeds, the action sampler and the minibatch shuffler
    if env_fns is None:
        raise ValueError("ppo.train needs env_fns (the app's ppo stage builds them from the experiment)")
    if len(env_fns) != p.num_envs:
        raise ValueError(f"train.ppo.num_envs is {p.num_envs} but {len(env_fns)} env factories were given")
    envs = make_vector_env(env_fns, p.vector)
    try:
        obs_spec = envs.get_attr("obs_spec")[0]
        obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
        sampler = torch.Generator().manual_seed(exp.seed)
        shuffler = np.random.default_rng(exp.seed)

        resume = load_checkpoint(ckpt_path) if p.resume and ckpt_path.is_file() else None
        if p.resume and resume is None:
            print(f"ppo: resume requested but {ckpt_path} does not exist; starting fresh")
        init = exp.agent.init or ctx.checkpoint
        if resume is None and init is not None and Path(init).resolve() == policy_path.resolve():
            # the bc stage wrote results/<name>/policy.pt, which PPO overwrites: keep the BC policy beside it
            kept = out / "bc_policy.pt"
            atomic_write_bytes(kept, Path(init).read_bytes())
            init = kept
            if csv_path.is_file():  # and the bc stage's train.csv, which PPO's train.csv replaces
                os.replace(csv_path, out / "bc_train.csv")
        if resume is None and init is not None:
            print(f"ppo: actor initialised from {init}")
        agent, _ = build_agent(obs_dim, act_dim, p, Path(init) if (init and resume is None) else None, obs_spec)
        if resume is not None:
            agent = _agent_from_checkpoint(resume, p, obs_spec)
        optimizer = torch.optim.Adam(agent.parameters(), lr=p.learning_rate, eps=1e-5)

        update, global_step, wall_offset = 0, 0, 0.0
        history: list[dict] = []  # the train.csv rows so far, saved in every checkpoint
        if resume is not None:
            optimizer.load_state_dict(resume["optimizer"])
            update, global_step, wall_offset = resume["update"], resume["global_step"], resume["wall_time_s"]
            sampler.set_state(resume["torch_rng"])
            shuffler.bit_generator.state = resume["np_rng"]
            _set_env_rng_states(envs, resume["env_rngs"])
            history = list(resume["rows"])
            init = resume["init"]  # what the run was bootstrapped from (not a bc stage re-run now)
            print(f"ppo: resumed at update {update}, step {global_step}/{p.total_steps}")
            next_obs, _ = envs.reset()  # episodes in progress at the checkpoint cannot be restored: fresh ones
        else:
            next_obs, _ = envs.reset(seed=exp.seed)
            if (init is None or p.refit_obs_norm) and p.obs_norm_steps > 0:
                global_step += _fit_obs_norm(envs, agent, next_obs, p.obs_norm_steps, sampler, p.obs_std_floor,
                                             keep_function=init is not None)
                next_obs, _ = envs.reset()

        def checkpoint_state() -> dict:
            return {"update": update, "global_step": global_step, "wall_time_s": wall_offset + time.perf_counter() - t0,
                    "torch_rng": sampler.get_state(), "np_rng": shuffler.bit_generator.state,
                    "env_rngs": _env_rng_states(envs), "obs_spec": obs_spec, "params": p.model_dump(mode="json"),
                    "init": str(init) if init else None, "rows": list(history)}

        def write_checkpoint() -> None:
            save_checkpoint(ckpt_path, agent, optimizer, checkpoint_state())
            save_policy(policy_path, agent.actor, obs_spec, "ppo", exp.model_dump(mode="json"),
                        update=update, global_step=global_step, init=str(init) if init else None)

        # ---- rollout storage (T, N); `valid` is False on NEXT_STEP reset steps
        obs = torch.zeros((p.num_steps, p.num_envs, obs_dim))
        actions = torch.zeros((p.num_steps, p.num_envs, act_dim))
        logprobs = torch.zeros((p.num_steps, p.num_envs))
        rewards = np.zeros((p.num_steps, p.num_envs))
        values = np.zeros((p.num_steps, p.num_envs))
        terminated = np.zeros((p.num_steps, p.num_envs), dtype=bool)
        truncated = np.zeros((p.num_steps, p.num_envs), dtype=bool)
        valid = np.zeros((p.num_steps, p.num_envs), dtype=bool)
        autoreset = np.zeros(p.num_envs, dtype=bool)  # fresh reset: the next step is a real transition
        tracker = EpisodeTracker(p.num_envs)
        # On resume train.csv is rewritten from the checkpoint's rows: rows logged after it (a crash) and
        # any file another stage wrote meanwhile are replaced, so no row is duplicated or missing.
        log = CsvLog(csv_path, TRAIN_COLUMNS)
        for row in history:
            log.write(row)
        t0 = time.perf_counter()
        committed_step = global_step  # global_step at the last update
        bar = tqdm(total=p.total_steps, initial=min(global_step, p.total_steps), desc=f"ppo {exp.name}",
                   unit="step", disable=not p.progress_bar, dynamic_ncols=True, smoothing=0.05)
        try:
            with Interrupts() as interrupts:
                while global_step < p.total_steps:
                    t_update = time.perf_counter()
                    frac = max(1.0 - global_step / p.total_steps, 0.0)
                    lr = p.learning_rate * frac if p.anneal_lr else p.learning_rate
                    for group in optimizer.param_groups:
                        group["lr"] = lr

                    # ---- collect a rollout (the model is that of the last update: safe to stop here)
                    next_obs_t = torch.as_tensor(next_obs, dtype=torch.float32)
                    steps_before = global_step
                    for step in range(p.num_steps):
                        if interrupts.requested:
                            raise Stop
                        obs[step] = next_obs_t
                        valid[step] = ~autoreset
                        with torch.no_grad():
                            action, logprob, _, value = agent.get_action_and_value(next_obs_t, generator=sampler)
                        actions[step], logprobs[step], values[step] = action, logprob, value.numpy()
                        next_obs, reward, term, trunc, infos = envs.step(action.numpy().astype(np.float32))
                        rewards[step] = np.where(valid[step], reward, 0.0) * p.reward_scale
                        terminated[step], truncated[step] = episode_ends(term, trunc, infos, valid[step],
                                                                         p.bootstrap_on_lap)
                        tracker.step(reward, valid[step], term | trunc, infos)
                        global_step += int(valid[step].sum())
                        autoreset = term | trunc
                        next_obs_t = torch.as_tensor(next_obs, dtype=torch.float32)
                    bar.update(min(global_step, p.total_steps) - min(steps_before, p.total_steps))

                    # ---- GAE (bootstrapping V(s_final) on truncation, see compute_gae)
                    with torch.no_grad():
                        next_value = agent.get_value(next_obs_t).numpy()
                    advantages, returns = compute_gae(rewards, values, next_value, terminated, truncated, valid,
                                                      p.gamma, p.gae_lambda)

                    # ---- PPO update on the valid transitions (reset steps dropped)
                    keep = np.flatnonzero(valid.reshape(-1))
                    b_obs = obs.reshape(-1, obs_dim)[keep]
                    b_actions = actions.reshape(-1, act_dim)[keep]
                    b_logprobs = logprobs.reshape(-1)[keep]
                    b_adv = torch.as_tensor(advantages.reshape(-1)[keep], dtype=torch.float32)
                    b_returns = torch.as_tensor(returns.reshape(-1)[keep], dtype=torch.float32)
                    b_values = torch.as_tensor(values.reshape(-1)[keep], dtype=torch.float32)
                    warmup = update < p.critic_warmup
                    stats = ppo_update(agent, optimizer, p, b_obs, b_actions, b_logprobs, b_adv, b_returns,
                                       b_values, shuffler, critic_only=warmup)
                    update += 1

                    # ---- log one row per update
                    episodes = tracker.pop()
                    now = time.perf_counter()
                    y, v = b_returns.numpy(), b_values.numpy()
                    var_y = float(np.var(y))
                    row = {
                        "global_step": global_step,
                        "episodic_return": _mean(e["return"] for e in episodes),
                        "episodic_length": _mean(e["length"] for e in episodes),
                        "lap_rate": _mean(bool(e.get("lap_completed", False)) for e in episodes),
                        "collision_rate": _mean(bool(e.get("collided", False)) for e in episodes),
                        **stats,
                        "sps": (global_step - steps_before) / max(now - t_update, 1e-9),
                        "wall_time_s": wall_offset + now - t0,
                        "update": update,
                        "episodes": len(episodes),
                        "lap_time_s": _mean(e.get("lap_time_s") for e in episodes),
                        "mean_abs_offset_m": _mean(e.get("mean_abs_offset_m") for e in episodes),
                        "log_std": agent.actor.log_std.mean().item(),
                        "explained_variance": math.nan if var_y == 0 else 1.0 - float(np.var(y - v)) / var_y,
                        "learning_rate": lr,
                    }
                    log.write(row)
                    history.append(row)
                    committed_step = global_step
                    bar.set_postfix(lap=f"{row['lap_rate']:.2f}", coll=f"{row['collision_rate']:.2f}",
                                    ret=f"{row['episodic_return']:.0f}", sps=f"{row['sps']:.0f}",
                                    warmup="y" if warmup else "n")
                    if on_update is not None:
                        on_update(update, agent)
                    if update % p.checkpoint_every == 0 or global_step >= p.total_steps:
                        write_checkpoint()
                    if interrupts.requested:
                        raise Stop
        except Stop:
            global_step = committed_step  # a partial rollout is discarded, and so are its steps
            write_checkpoint()
            print(f"ppo: stopped at update {update}, step {global_step}/{p.total_steps}; checkpoint {ckpt_path} "
                  f"(continue with --set train.ppo.resume=true)")
            raise KeyboardInterrupt from None
        finally:
            bar.close()
            log.close()
        if not policy_path.is_file():
            write_checkpoint()  # resumed a finished run
        return policy_path
    finally:
        envs.close()


def _agent_from_checkpoint(blob: dict, p: PPOParams, obs_spec: dict) -> ActorCritic:
    from agents.policy import check_obs_spec

    check_obs_spec(blob["obs_spec"], obs_spec, "PPO checkpoint")
    arch = blob["arch"]
    actor = Actor(arch["obs_dim"], arch["act_dim"], arch["hidden"], arch["layers"])
    actor.load_state_dict(blob["actor"])
    critic = Critic(arch["obs_dim"], arch["hidden"], arch["layers"])
    critic.load_state_dict(blob["critic"])
    return ActorCritic(actor, critic)


def _fit_obs_norm(envs, agent: ActorCritic, first_obs: np.ndarray, steps: int, sampler: torch.Generator,
                  floor: float = 0.0, keep_function: bool = False) -> int:
    """Fix ObsNorm (actor and critic) to the statistics of `steps` steps of the initial policy.

    From scratch the fresh actor simply gets the statistics; a BC actor is `renormalise`d (same actions).
    """
    seen, count, nxt = [first_obs], 0, first_obs
    while count < steps:
        with torch.no_grad():
            action, _, _, _ = agent.get_action_and_value(torch.as_tensor(nxt, dtype=torch.float32), generator=sampler)
        nxt, _, _, _, _ = envs.step(action.numpy().astype(np.float32))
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


def ppo_update(agent: ActorCritic, optimizer: torch.optim.Optimizer, p: PPOParams, b_obs, b_actions, b_logprobs,
               b_adv, b_returns, b_values, shuffler: np.random.Generator, critic_only: bool = False) -> dict:
    """`update_epochs` passes of minibatch SGD on the clipped PPO objective (value loss only in warm-up)."""
    n = len(b_obs)
    mb_size = max(1, n // p.num_minibatches)
    pg_losses, v_losses, entropies, kls, clipfracs = [], [], [], [], []
    params = list(agent.critic.parameters()) if critic_only else list(agent.parameters())
    for _epoch in range(p.update_epochs):
        order = shuffler.permutation(n)
        for start in range(0, n - mb_size + 1, mb_size):
            mb = torch.as_tensor(order[start:start + mb_size])
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_actions[mb])
            logratio = newlogprob - b_logprobs[mb]
            ratio = logratio.exp()
            with torch.no_grad():
                kls.append(float(((ratio - 1) - logratio).mean()))  # the k3 estimator (CleanRL)
                clipfracs.append(float(((ratio - 1.0).abs() > p.clip_coef).float().mean()))

            mb_adv = b_adv[mb]
            if p.norm_adv and len(mb) > 1:
                mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)

            # clipped surrogate (paper eq. 6)
            pg_loss = torch.max(-mb_adv * ratio, -mb_adv * torch.clamp(ratio, 1 - p.clip_coef, 1 + p.clip_coef)).mean()

            # clipped value loss
            if p.clip_vloss:
                v_unclipped = (newvalue - b_returns[mb]) ** 2
                v_clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb], -p.clip_coef, p.clip_coef)
                v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_returns[mb]) ** 2).mean()
            else:
                v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()

            entropy_loss = entropy.mean()
            loss = v_loss * p.vf_coef if critic_only else pg_loss - p.ent_coef * entropy_loss + v_loss * p.vf_coef
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, p.max_grad_norm)
            if critic_only:
                for q in agent.actor.parameters():
                    q.grad = None  # Adam skips them: the actor (and its moments) stay untouched
            optimizer.step()
            pg_losses.append(pg_loss.item())
            v_losses.append(v_loss.item())
            entropies.append(entropy_loss.item())
        if p.target_kl is not None and not critic_only and np.mean(kls[-max(1, n // mb_size):]) > p.target_kl:
            break
    return {"policy_loss": _mean(pg_losses), "value_loss": _mean(v_losses), "entropy": _mean(entropies),
            "approx_kl": _mean(kls), "clipfrac": _mean(clipfracs)}


# ---------------------------------------------------------------------------------------------------- stage


