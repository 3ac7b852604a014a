"""Stage `ppo`: PPO (paper eq. 6) bends the horizon path around static obstacles, bootstrapped by BC.

CleanRL's ppo_continuous_action, read top to bottom in `train`: collect a rollout into a
`RolloutBuffer` (agents/rollout.py), GAE, `ppo_update` (clipped surrogate and clipped value loss),
one log row. The actor is the BC `Actor` (4 x 256 tanh, state-independent log-std), the critic a
4 x 256 tanh MLP. pwl adds what the paper's setting needs:

- the actor starts from a BC checkpoint (`agent.init`, or the `bc` stage earlier in the run) with a
  small log-std so the BC behaviour survives, and an optional critic warm-up (value-only updates
  for the first K rollouts) so the first policy gradients use a sensible baseline;
- gymnasium 1.x NEXT_STEP autoreset: the reset step is not a transition, a time-limit truncation
  (and a completed lap, `bootstrap_on_lap`) bootstraps with V(s_final) (agents/rollout.py);
- checkpoints every N updates and on Ctrl-C (model, optimiser, RNG states, counters, the episodes
  in progress as a journal of their resets and actions), and `train.ppo.resume: true` continues a
  run exactly as if it had not stopped (train.csv rewritten without gaps or duplicates; the
  episodes replayed, agents/rollout.py `replay_episodes`);
- the envs on every free core (`vector: auto`, agents/vector.py), each worker acting and stepping
  its groups of envs through the whole rollout with a numpy copy of the actor (`groups`,
  agents/rollout.py); the update in bfloat16 where the CPU has it (`matmul_precision: auto`,
  agents/ppo_update.py), fused Adam; TensorBoard if asked (`log`);
- a classifier actor (the lattice's candidates, agents/candidates.py) trained as a policy over its
  classes (agents/ppo_model.py `CandidateRolloutPolicy`; the update's categorical log-probs,
  agents/ppo_update.py `_logprob_entropy`).

The budget `total_steps` is counted in planning steps (one env step = 0.1 s of simulation).
"""
from __future__ import annotations

import io
import logging
import math
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import gymnasium as gym
import numpy as np
import pydantic
import torch
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from agents.policy import CheckpointError, save_policy
from agents.ppo_model import (ActorCritic, RolloutPolicy, agent_from_checkpoint, build_agent, fit_obs_norm,  # noqa: F401
                              floor_obs_norm, renormalise, rollout_policy, rollout_values)
from agents.ppo_update import ActorCriticAdam, mean_of_numbers, ppo_update, resolve_precision
from agents.rollout import (Batch, EpisodeJournal, EpisodeTracker, ReplayError, RolloutBuffer, lockstep_rollout,
                            replay_episodes, run_group)
from agents.train_log import TrainLog, check_backends
from agents.vector import BatchedVectorEnv, env_groups, env_rng_states, make_vector_env, set_env_rng_states
from pwl.core.interfaces import StrictModel
from pwl.core.memory import keep_freed_memory
from pwl.core.results import atomic_write_bytes

log = logging.getLogger("pwl")

TRAIN_COLUMNS = ["global_step", "episodic_return", "episodic_length", "lap_rate", "collision_rate", "policy_loss",
                 "value_loss", "entropy", "approx_kl", "clipfrac", "sps", "wall_time_s",
                 # pwl's extras, after the stable CleanRL-style names
                 "update", "episodes", "lap_time_s", "mean_abs_offset_m", "log_std", "explained_variance",
                 "learning_rate", "rollout_s", "env_s", "update_s", "bc_loss"]
CHECKPOINT_FORMAT = "pwl-ppo-train/1"
CHECKPOINT_NAME = "ppo_checkpoint.pt"
POLICY_NAME, CSV_NAME = "policy.pt", "train.csv"  # the run's final policy and PPO's log
SNAPSHOTS = "snapshots"  # train.ppo.snapshot_every: snapshots/policy_<global step>.pt


class SelectParams(StrictModel):
    """`train.ppo.select`: after training, the stage's policy.pt is the snapshot (`snapshot_every`) with the most
    clean laps on `episodes` validation episodes (seeds `seed` + k, the eval section's env; ties: the shorter
    mean lap time, then the later snapshot); pwl/app/pipeline/select.py."""

    episodes: int = pydantic.Field(200, ge=1)
    seed: int = pydantic.Field(3_000_000, ge=0)  # kept apart from the eval seeds the docs report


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
    # x the clipped surrogate: 0 leaves the BC term alone (an ablation: what the return adds to the fine-tune)
    pg_coef: float = pydantic.Field(1.0, ge=0)
    vf_coef: float = pydantic.Field(0.5, ge=0)
    max_grad_norm: float = pydantic.Field(0.5, gt=0)
    target_kl: Optional[float] = pydantic.Field(None, gt=0)  # stop an update's epochs early above this
    log_std_init: float = -1.6  # initial log-std of every offset (std 0.2 m); small keeps BC's behaviour
    # a classifier's (train.bc.head: candidates) rollout and update policy softmax(logits / temperature):
    # < 1 samples nearer its argmax, which is what is evaluated (the BC term keeps the plain logits)
    temperature: float = pydantic.Field(1.0, gt=0)
    critic_warmup: int = pydantic.Field(0, ge=0)  # rollouts of value-only updates before the actor moves
    # + bc_coef x L1(actor mean - expert offsets) on bc_batch demonstrations per actor step (DAPG-style, 0 = off):
    # a fine-tune stays near its teacher where PPO's return says nothing (docs/nudging.md)
    bc_coef: float = pydantic.Field(0.0, ge=0)
    bc_batch: int = pydantic.Field(256, ge=1)  # demonstrations per BC minibatch
    bc_dataset: Optional[Path] = None  # default: the latest collect/dagger stage's data set of this run
    reward_scale: float = pydantic.Field(0.01, gt=0)  # rewards x this for the losses (returns logged raw)
    bootstrap_on_lap: bool = True  # a completed lap ends the episode like a time limit (agents/rollout.py)
    obs_norm_steps: int = pydantic.Field(4096, ge=0)  # from scratch: steps whose obs set the ObsNorm
    obs_std_floor: float = pydantic.Field(0.1, ge=0)  # ObsNorm std floor (obs are metres), see floor_obs_norm
    refit_obs_norm: bool = False  # BC init: refit ObsNorm on obs_norm_steps steps (actor function kept)
    hidden: int = pydantic.Field(256, ge=1)  # from scratch only (a BC actor keeps its architecture)
    layers: int = pydantic.Field(4, ge=1)
    # auto: batched when > 1 core is free, else sync; batched = `workers` processes x k envs (agents/vector.py)
    vector: Literal["auto", "sync", "async", "batched"] = "auto"
    workers: Optional[int] = pydantic.Field(None, ge=1)  # batched: processes (default: the free cores, <= groups)
    # the rollout acts on and steps the envs in this many groups (batched: each group's whole rollout in
    # its worker, no round trip per step); the numbers depend on num_envs and groups, not on vector/workers
    groups: int = pydantic.Field(2, ge=1)
    checkpoint_every: int = pydantic.Field(10, ge=1)  # updates between checkpoints
    snapshot_every: int = pydantic.Field(0, ge=0)  # planning steps between policy snapshots (0: none), + the last
    select: Optional[SelectParams] = None  # the policy chosen among the snapshots on validation episodes
    # the training envs' obstacles.count (random layouts; None: the experiment's): harder episodes than the
    # experiment's; validation (select) and eval keep theirs
    obstacles_count: Optional[Union[int, list[int], dict[str, Any]]] = None
    resume: bool = False  # continue from results/<name>/ppo_checkpoint.pt
    log: list[str] = ["csv"]  # + tensorboard: CleanRL's scalars in <run>/tensorboard (agents/train_log.py)
    progress_bar: bool = True
    # the update's products: auto = bfloat16 hidden layers where the CPU has bfloat16 arithmetic, else
    # highest (float32); highest / high / medium: torch's float32 matmul precision (agents/ppo_update.py)
    matmul_precision: Literal["auto", "bfloat16", "highest", "high", "medium"] = "auto"
    torch_threads: int = pydantic.Field(1, ge=1)  # rollout inference (env workers have one core each)
    # the update's actor and critic passes in two threads (None: when the envs run batched, i.e. cores are free)
    parallel_update: Optional[bool] = None

    @pydantic.field_validator("log")
    @classmethod
    def _log(cls, v: list[str]) -> list[str]:
        return check_backends(v)

    @pydantic.model_validator(mode="after")
    def _select_needs_snapshots(self) -> "PPOParams":
        if self.select is not None and self.snapshot_every == 0:
            raise ValueError("train.ppo.select chooses among snapshots: set train.ppo.snapshot_every (planning steps)")
        return self


# ---------------------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path: Path, agent: ActorCritic, optimizer: ActorCriticAdam, state: dict) -> None:
    """Everything needed to continue: weights, Adam moments, RNG states, counters (atomic)."""
    blob = {"format": CHECKPOINT_FORMAT, "actor": agent.actor.state_dict(), "critic": agent.critic.state_dict(),
            "arch": agent.actor.arch(), "optimizer": optimizer.state_dict(), **state}
    buf = io.BytesIO()
    torch.save(blob, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)  # nothing in a shared folder executes
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a readable PPO checkpoint ({e.__class__.__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a pwl PPO training checkpoint ({CHECKPOINT_FORMAT})")
    return blob


def is_finished(out_dir: Path, total_steps: int) -> bool:
    """Whether `out_dir` holds a PPO run that reached `total_steps` (its checkpoint and policy.pt)."""
    ckpt, policy = Path(out_dir) / CHECKPOINT_NAME, Path(out_dir) / POLICY_NAME
    if not (ckpt.is_file() and policy.is_file()):
        return False
    try:
        return load_checkpoint(ckpt)["global_step"] >= total_steps
    except (CheckpointError, KeyError):
        return False


# ---------------------------------------------------------------------------------------------------- Ctrl-C


class Stop(Exception):
    """Ctrl-C arrived: leave the rollout, checkpoint the model as at the last update, exit."""


class Interrupts:
    """First Ctrl-C asks to stop at the next safe point (checkpoint written); a second one aborts."""

    def __init__(self, on_request: Callable[[], None] | None = None):
        self.requested, self._on_request = False, on_request  # on_request: tell the env workers at once
        self._old = None

    def __enter__(self) -> "Interrupts":
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        if self._on_request is not None:
            self._on_request()
        log.warning("\nppo: Ctrl-C, writing a checkpoint and stopping (Ctrl-C again to abort)")

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


# ---------------------------------------------------------------------------------------------------- training


@dataclass
class Run:
    """A training run's state: what a checkpoint saves. The envs' part (observations, NEXT_STEP
    flags, episode sums and journal, np_random states) is that after the last whole rollout, so a
    checkpoint written when a Ctrl-C stops a rollout continues as if the rollout had not begun."""

    agent: ActorCritic
    optimizer: ActorCriticAdam
    sampler: torch.Generator  # the actions
    shuffler: np.random.Generator  # the minibatches
    obs_spec: dict
    init: Optional[str]  # the policy the actor started from
    tracker: EpisodeTracker
    journal: EpisodeJournal  # what rebuilds the episodes in progress on resume
    next_obs: np.ndarray = None
    autoreset: np.ndarray = None  # (N,): the next step of that env is a NEXT_STEP reset step
    env_rngs: list[dict] = field(default_factory=list)  # the envs' np_random states
    update: int = 0
    global_step: int = 0
    committed_step: int = 0  # global_step at the last update (a stopped rollout's steps do not count)
    wall_offset: float = 0.0  # wall time of the runs before a resume
    t0: float = field(default_factory=time.perf_counter)
    rows: list[dict] = field(default_factory=list)  # train.csv so far, saved in every checkpoint
    params: dict = field(default_factory=dict)  # train.ppo, as run

    def state(self) -> dict:
        return {"update": self.update, "global_step": self.global_step,
                "wall_time_s": self.wall_offset + time.perf_counter() - self.t0,
                "torch_rng": self.sampler.get_state(), "np_rng": self.shuffler.bit_generator.state,
                "env_rngs": list(self.env_rngs), "obs_spec": self.obs_spec, "params": self.params,
                "init": self.init, "rows": list(self.rows),
                "next_obs": torch.from_numpy(np.array(self.next_obs, dtype=np.float32)),
                "autoreset": [bool(a) for a in self.autoreset], "episodes": self.journal.state(),
                "episode_sums": self.tracker.state()}


def start(exp, ctx, p: PPOParams, envs, out: Path) -> Run:
    """A fresh run (actor from `agent.init` / the bc stage's policy, or from scratch) or a resumed one."""
    # as unpickled from a worker whatever the vector env: the checkpoints' pickles (their memo of
    # shared strings) and so policy.pt's bytes are the same from a sync and a batched run
    obs_spec = pickle.loads(pickle.dumps(envs.get_attr("obs_spec")[0]))
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    sampler = torch.Generator().manual_seed(exp.seed)
    shuffler = np.random.default_rng(exp.seed)
    tracker, journal = EpisodeTracker(p.num_envs), EpisodeJournal(p.num_envs, act_dim)
    ckpt = out / CHECKPOINT_NAME
    if p.resume and ckpt.is_file():
        blob = load_checkpoint(ckpt)
        agent = agent_from_checkpoint(blob, obs_spec, str(ckpt))
        run = Run(agent, ActorCriticAdam(agent, p.learning_rate), sampler, shuffler,
                  obs_spec, blob["init"], tracker, journal, update=blob["update"], global_step=blob["global_step"],
                  wall_offset=blob["wall_time_s"], rows=list(blob["rows"]))
        run.optimizer.load_state_dict(blob["optimizer"])
        sampler.set_state(blob["torch_rng"])
        shuffler.bit_generator.state = blob["np_rng"]
        _restore_episodes(run, blob, envs, ckpt, p.num_envs, act_dim)
        log.info(f"ppo: resumed at update {run.update}, step {run.global_step}/{p.total_steps}")
    else:
        if p.resume:
            log.info(f"ppo: resume requested but {ckpt} does not exist; starting fresh")
        for stale in (out / SNAPSHOTS).glob("policy_*.pt"):  # an earlier run's snapshots are not this run's
            stale.unlink()
        init = exp.agent.init or ctx.checkpoint
        if init is not None and Path(init).resolve() == (out / POLICY_NAME).resolve():
            init = _keep_init_policy(Path(init), out)
        if init is not None:
            log.info(f"ppo: actor initialised from {init}")
        torch.manual_seed(exp.seed)  # fresh weights: the same for a seed whatever ran before in the process
        agent, _ = build_agent(obs_dim, act_dim, p, Path(init) if init else None, obs_spec,
                               exp.agent.allow_model_mismatch)
        # str(Path(...)): a string of its own, not the config's agent.init object, so that policy.pt's pickle
        # (its memo of shared objects) is the same when the run is resumed and `init` comes from the checkpoint
        run = Run(agent, ActorCriticAdam(agent, p.learning_rate), sampler, shuffler,
                  obs_spec, str(Path(init)) if init else None, tracker, journal)
        run.next_obs, _ = envs.reset(seed=exp.seed)
        starts = [{"seed": exp.seed + i} for i in range(p.num_envs)]  # how every vector env seeds env i
        if (init is None or p.refit_obs_norm) and p.obs_norm_steps > 0:
            run.global_step += fit_obs_norm(envs, agent, run.next_obs, p.obs_norm_steps, sampler, p.obs_std_floor,
                                            keep_function=init is not None)
            starts = [{"rng": state} for state in env_rng_states(envs)]
            run.next_obs, _ = envs.reset()
        for i, begun in enumerate(starts):
            journal.began(i, begun)
        run.autoreset, run.env_rngs = np.zeros(p.num_envs, dtype=bool), env_rng_states(envs)
    run.agent.temperature = p.temperature  # a classifier's softmax(logits / temperature); offsets ignore it
    run.committed_step, run.params = run.global_step, p.model_dump(mode="json")
    run.t0 = time.perf_counter()
    return run


def _restore_episodes(run: Run, blob: dict, envs, ckpt: Path, num_envs: int, act_dim: int) -> None:
    """The envs as at the checkpoint: every episode in progress replayed from the journal
    (agents/rollout.py `replay_episodes`), then the checkpoint's np_random states, NEXT_STEP flags
    and episode sums. A checkpoint of an older version (no journal) starts fresh episodes instead."""
    if len(blob.get("env_rngs", ())) != num_envs:
        raise CheckpointError(f"{ckpt} holds the state of {len(blob.get('env_rngs', ()))} envs; "
                              f"train.ppo.num_envs is {num_envs}")
    if "episodes" not in blob:
        log.warning(f"ppo: {ckpt} predates the episode journal: the episodes in progress at the checkpoint "
                    "restart (the run continues, but not as the uninterrupted one would)")
        set_env_rng_states(envs, blob["env_rngs"])
        for i, state in enumerate(env_rng_states(envs)):
            run.journal.began(i, {"rng": state})
        run.next_obs, _ = envs.reset()
        run.autoreset, run.env_rngs = np.zeros(num_envs, dtype=bool), env_rng_states(envs)
        return
    try:
        if len(blob["episodes"]) != num_envs:
            raise ValueError(f"the episodes of {len(blob['episodes'])} envs for {num_envs}")
        journal = EpisodeJournal.from_state(blob["episodes"], act_dim)
        next_obs = np.asarray(blob["next_obs"], dtype=np.float32)
        autoreset = np.array(blob["autoreset"], dtype=bool)
        run.tracker.load(blob["episode_sums"])
        if next_obs.shape != (num_envs, envs.single_observation_space.shape[0]) or autoreset.shape != (num_envs,):
            raise ValueError(f"observations of shape {next_obs.shape}")
        replay_episodes(envs, journal, next_obs, autoreset)
    except ReplayError as e:
        raise CheckpointError(f"{ckpt}: cannot continue the episodes in progress: {e}") from None
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ckpt}: damaged PPO checkpoint ({e.__class__.__name__}: {e})") from None
    set_env_rng_states(envs, blob["env_rngs"])
    run.journal, run.next_obs, run.autoreset, run.env_rngs = journal, next_obs, autoreset, list(blob["env_rngs"])


def _keep_init_policy(init: Path, out: Path) -> Path:
    """`init` is the policy.pt this run will overwrite (a results folder of an older version, whose
    bc stage wrote policy.pt + train.csv): keep them as bc_policy.pt and bc_train.csv first."""
    kept = out / "bc_policy.pt"
    atomic_write_bytes(kept, init.read_bytes())
    if (out / CSV_NAME).is_file():
        os.replace(out / CSV_NAME, out / "bc_train.csv")
    return kept


def collect_rollout(envs, groups: list[tuple[int, int]], run: Run, buffer: RolloutBuffer,
                    interrupts: Interrupts) -> float:
    """Fill `buffer` with `num_steps` steps of every env under the current policy, group by group,
    and move the run's env state (observations, NEXT_STEP flags, episode sums and journal, env
    RNG states) past it; returns the seconds the envs stepped (a worker's mean where they ran batched).

    A `BatchedVectorEnv` runs each group's whole rollout in its worker (agents/rollout.py
    `run_group`); other vector envs step all the groups in lockstep here (`lockstep_rollout`). The
    numbers are the same: the noise of (step, env) is drawn up front, a group's actions come from
    its own observations, and the buffer and the episode log are indexed by (step, env). A Ctrl-C
    stops the rollout within a step (`Stop`); its steps are discarded and the run's state, the
    sampler's included, is left as before the rollout.
    """
    if interrupts.requested:  # a Ctrl-C during the last update: not a whole rollout more
        raise Stop
    policy = rollout_policy(run.agent)
    T, N, A = buffer.num_steps, buffer.num_envs, buffer.actions.shape[-1]
    sampler_state = run.sampler.get_state()
    noise = torch.randn((T, N, A), generator=run.sampler).numpy()
    obs, autoreset = np.asarray(run.next_obs, dtype=np.float32), run.autoreset
    if isinstance(envs, BatchedVectorEnv):  # the workers run one BLAS thread each
        rolls = envs.map_groups(run_group, [(policy, noise[:, lo:hi], obs[lo:hi], autoreset[lo:hi])
                                            for lo, hi in groups])
        env_s = sum(roll.env_s for roll in rolls) / envs.num_workers
    else:
        with threadpool_limits(1, user_api="blas"):  # few-row GEMMs: as in a worker (a second thread only spins)
            rolls, env_s = lockstep_rollout(envs, groups, policy, noise, obs, autoreset, lambda: interrupts.requested)
    if interrupts.requested:
        run.sampler.set_state(sampler_state)  # as at the last update: a resumed run draws this rollout's noise
        raise Stop
    if any(roll.steps < T for roll in rolls):
        raise RuntimeError("a rollout stopped early without a Ctrl-C")
    for (lo, _), roll in zip(groups, rolls):
        buffer.add_group(lo, roll)
        run.tracker.add_group(lo, roll)
        run.journal.add_group(lo, roll)
    run.global_step += int(buffer.valid.sum())
    run.next_obs = np.concatenate([roll.next_obs for roll in rolls])
    run.autoreset = np.concatenate([roll.autoreset for roll in rolls])
    run.env_rngs = [state for roll in rolls for state in roll.rngs]
    return env_s


def log_row(run: Run, episodes: list[dict], stats: dict, batch: Batch, lr: float, steps: int,
            times: dict[str, float]) -> dict:
    """The train.csv row of one update (rates over the episodes that ended in its rollout)."""
    now = time.perf_counter()
    y, v = batch.returns.numpy(), batch.values.numpy()
    var_y = float(np.var(y))
    return {
        "global_step": run.global_step,
        "episodic_return": mean_of_numbers(e["return"] for e in episodes),
        "episodic_length": mean_of_numbers(e["length"] for e in episodes),
        "lap_rate": mean_of_numbers(bool(e.get("lap_completed", False)) for e in episodes),
        "collision_rate": mean_of_numbers(bool(e.get("collided", False)) for e in episodes),
        **stats,
        "sps": steps / max(now - times["start"], 1e-9),
        "wall_time_s": run.wall_offset + now - run.t0,
        "update": run.update,
        "episodes": len(episodes),
        "lap_time_s": mean_of_numbers(e.get("lap_time_s") for e in episodes),
        "mean_abs_offset_m": mean_of_numbers(e.get("mean_abs_offset_m") for e in episodes),
        "log_std": math.nan if run.agent.categorical else run.agent.actor.log_std.mean().item(),
        "explained_variance": math.nan if var_y == 0 else 1.0 - float(np.var(y - v)) / var_y,
        "learning_rate": lr,
        "rollout_s": times["rollout"], "env_s": times["env"], "update_s": times["update"],
    }


def save(run: Run, out: Path, exp, snapshot: bool = False) -> None:
    """ppo_checkpoint.pt (to continue) and policy.pt (the actor, for eval), both atomic; `snapshot`: the actor
    also as snapshots/policy_<global step>.pt. policy.pt records the experiment without `train.ppo.resume`
    (how it was run, not what): a resumed run's policy.pt is the uninterrupted run's, byte for byte."""
    save_checkpoint(out / CHECKPOINT_NAME, run.agent, run.optimizer, run.state())
    config = exp.model_dump(mode="json")
    if isinstance(config.get("train", {}).get("ppo"), dict):
        config["train"]["ppo"].pop("resume", None)
    paths = [out / POLICY_NAME]
    if snapshot:
        (out / SNAPSHOTS).mkdir(exist_ok=True)
        paths.append(out / SNAPSHOTS / f"policy_{run.global_step:09d}.pt")
    for path in paths:
        save_policy(path, run.agent.actor, run.obs_spec, "ppo", config,
                    update=run.update, global_step=run.global_step, init=run.init)


def _demo_tensors(agent: ActorCritic, demos: tuple[np.ndarray, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """The BC term's (observations, targets): the expert's actions, or for a classifier (agents/candidates.py)
    the classes of its choices (HeadError if a label is no candidate of the actor's lattice)."""
    obs = torch.as_tensor(demos[0], dtype=torch.float32)
    if agent.categorical:
        return obs, torch.as_tensor(agent.actor.table.labels(np.asarray(demos[0]), np.asarray(demos[1]),
                                                             "train.ppo BC term"))
    return obs, torch.as_tensor(demos[1], dtype=torch.float32)


def train(exp, ctx, params: PPOParams | None = None, env_fns: list[Callable[[], gym.Env]] | None = None,
          on_update: Callable[[int, ActorCritic], None] | None = None,
          demos: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Run PPO for `exp` on the envs `env_fns` build (the app's ppo stage; tests use toy tasks); returns
    policy.pt. `on_update(update, agent)` after every train.csv row; `demos` (obs, expert actions): the BC term."""
    p = params or PPOParams(**exp.stage_params("ppo"))
    if env_fns is None:
        raise ValueError("ppo.train needs env_fns (the app's ppo stage builds them from the experiment)")
    if len(env_fns) != p.num_envs:
        raise ValueError(f"train.ppo.num_envs is {p.num_envs} but {len(env_fns)} env factories were given")
    out = Path(ctx.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(p.torch_threads)
    keep_freed_memory()  # the update's tensors are reused from the heap, not faulted in afresh every step
    envs = make_vector_env(env_fns, p.vector, p.workers, p.groups)
    groups = envs.groups if isinstance(envs, BatchedVectorEnv) else env_groups(p.num_envs, p.groups)
    parallel = p.parallel_update if p.parallel_update is not None else isinstance(envs, BatchedVectorEnv)
    pool = ThreadPoolExecutor(1, thread_name_prefix="ppo-critic") if parallel else None
    workers = envs.num_workers if isinstance(envs, BatchedVectorEnv) else 1
    level = resolve_precision(p.matmul_precision)
    log.info(f"ppo: {p.num_envs} envs, {type(envs).__name__} ({workers} process{'es' * (workers > 1)}, "
             f"{len(groups)} group{'s' * (len(groups) > 1)} of envs"
             f"{', each rolled out in its worker' if isinstance(envs, BatchedVectorEnv) else ' in lockstep'}), "
             f"{'parallel' if parallel else 'serial'} actor/critic update in {level}")
    try:
        run = start(exp, ctx, p, envs, out)
        demo_tensors = None if demos is None else _demo_tensors(run.agent, demos)
        # train.csv is rewritten from the checkpoint's rows: rows logged after it (a crash) are replaced
        logger = TrainLog(out / CSV_NAME, TRAIN_COLUMNS, p.log, rows=run.rows)
        buffer = RolloutBuffer(p.num_steps, p.num_envs, envs.single_observation_space.shape[0],
                               envs.single_action_space.shape[0], p.reward_scale, p.bootstrap_on_lap)
        bar = tqdm(total=p.total_steps, initial=min(run.global_step, p.total_steps), desc=f"ppo {exp.name}",
                   unit="step", disable=None if p.progress_bar else True, dynamic_ncols=True, smoothing=0.05)
        try:
            with Interrupts(envs.abort if isinstance(envs, BatchedVectorEnv) else None) as interrupts:
                while run.global_step < p.total_steps:
                    t_start, steps_before = time.perf_counter(), run.global_step
                    lr = p.learning_rate * max(1.0 - run.global_step / p.total_steps, 0.0) if p.anneal_lr \
                        else p.learning_rate
                    for group in run.optimizer.param_groups:
                        group["lr"] = lr

                    env_s = collect_rollout(envs, groups, run, buffer, interrupts)
                    bar.update(min(run.global_step, p.total_steps) - min(steps_before, p.total_steps))
                    t_rollout = time.perf_counter()

                    # the critic over the rollout and the last observations, then GAE (V(s_final) on truncation)
                    buffer.set_values(rollout_values(run.agent, buffer.obs))
                    next_value = rollout_values(run.agent, torch.as_tensor(run.next_obs, dtype=torch.float32))
                    buffer.compute_returns_and_advantage(next_value, p.gamma, p.gae_lambda)
                    batch = buffer.batch()  # the valid transitions (reset steps dropped)
                    warmup = run.update < p.critic_warmup
                    stats = ppo_update(run.agent, run.optimizer, p, batch, run.shuffler, critic_only=warmup, pool=pool,
                                       demos=demo_tensors)
                    run.update += 1

                    times = {"start": t_start, "rollout": t_rollout - t_start, "env": env_s,
                             "update": time.perf_counter() - t_rollout}
                    row = log_row(run, run.tracker.pop(), stats, batch, lr, run.global_step - steps_before, times)
                    logger.write(row)
                    run.rows.append(row)
                    run.committed_step = run.global_step
                    bar.set_postfix(lap=f"{row['lap_rate']:.2f}", coll=f"{row['collision_rate']:.2f}",
                                    ret=f"{row['episodic_return']:.0f}", sps=f"{row['sps']:.0f}",
                                    warmup="y" if warmup else "n")
                    if on_update is not None:
                        on_update(run.update, run.agent)
                    every = p.snapshot_every
                    snap = every > 0 and (run.global_step // every > steps_before // every
                                          or run.global_step >= p.total_steps)
                    if snap or run.update % p.checkpoint_every == 0 or run.global_step >= p.total_steps:
                        save(run, out, exp, snapshot=snap)
                    if interrupts.requested:
                        raise Stop
        except Stop:
            run.global_step = run.committed_step  # a partial rollout is discarded, and so are its steps
            save(run, out, exp)
            log.warning(f"ppo: stopped at update {run.update}, step {run.global_step}/{p.total_steps}; checkpoint "
                        f"{out / CHECKPOINT_NAME} (continue with --set train.ppo.resume=true)")
            raise KeyboardInterrupt from None
        finally:
            bar.close()
            logger.close()
        if not (out / POLICY_NAME).is_file():
            save(run, out, exp)  # resumed a finished run
        return out / POLICY_NAME
    finally:
        envs.close()
        if pool is not None:
            pool.shutdown()
