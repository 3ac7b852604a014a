"""Behavioral Cloning for path tracking (paper eq. 5): demonstrations (`collect`) and training (`bc`).

collect: the expert (the configured controller tracking the raceline, offsets 0) drives from
         seeded random starts; DART-style noise perturbs the executed steering so off-nominal
         states are visited. Each planning step records the policy observation and two labels:
           zero         eq. 5b: the expert tracks the waypoints, its offsets are 0
           expert_path  eq. 5a: offsets that move the horizon path onto the path the car actually
                        drove over the next predict_time (the expert's own tracking error)
bc:      supervised regression of the actor (the PPO actor, 4 x 256 tanh) onto a label set,
         L1 by default, Adam, minibatches; the budget is counted in training samples.
"""
from __future__ import annotations

import io
import json
import time
from functools import partial
from pathlib import Path
from typing import Annotated, Any, Literal, Optional

import numpy as np
import pydantic
import torch
from tqdm import tqdm

from agents.candidates import HeadParams
from agents.networks import Actor, adam
from agents.policy import CheckpointError, check_obs_spec
from pwl.core.interfaces import Controller, StrictModel
from pwl.core.planning import lateral_offsets
from pwl.core.results import CsvLog, atomic_write_bytes

DATASET_FORMAT = "pwl-demos/1"


# --------------------------------------------------------------------------- demonstrations


class NoisyController(Controller):
    """Wraps the expert: adds Gaussian steering noise, redrawn every planning step (DART).

    The label is the expert's intention (offsets 0 / the path it is steering for); the noise only
    decides which states get visited.
    """

    def __init__(self, expert: Controller, rng: np.random.Generator, steer_std: float):
        self.expert, self.rng, self.steer_std = expert, rng, float(steer_std)
        self.noise = 0.0

    @property
    def debug(self):
        return self.expert.debug

    @property
    def stats(self):
        return self.expert.stats

    def reset(self) -> None:
        self.expert.reset()

    def set_path(self, path: np.ndarray) -> None:
        self.expert.set_path(path)
        self.noise = float(self.rng.normal(0.0, self.steer_std)) if self.steer_std > 0 else 0.0

    def control(self, state) -> tuple[float, float]:
        steer, speed = self.expert.control(state)
        return steer + self.noise, speed


# Options of the stages that roll out episodes (collect, dagger).
Streams = Annotated[int, pydantic.Field(ge=1, le=64, description="independent streams of the stage's steps (steps / "
                                        "streams each), run on the free cores (the numbers depend on this, not on the cores)")]
OccludedShare = Annotated[float, pydantic.Field(ge=0, le=1, description="share of the stage's random layouts with "
                                                "one box hidden behind a wall (obstacles.occluded_share)")]


class CollectParams(StrictModel):
    """Stage `collect`: expert demonstrations."""

    steps: int = pydantic.Field(20_000, ge=10, description="planning steps of demonstrations")
    steer_noise: float = pydantic.Field(0.05, ge=0, description="DART steering noise std [rad]")
    noise_fraction: float = pydantic.Field(0.8, ge=0, le=1, description="share of episodes with noise")
    max_episode_steps: Optional[int] = pydantic.Field(None, ge=1, description="cut episodes (default: a lap)")
    expert: Optional[str] = pydantic.Field(None, description="an agent that plans the offsets (e.g. lattice); "
                                           "labels `expert` = its offsets. None: zero offsets")
    expert_params: dict[str, Any] = {}
    streams: Streams = 1
    occluded_share: OccludedShare = 0.0
    progress_bar: bool = True

    @pydantic.model_validator(mode="after")
    def _streams_have_steps(self) -> "CollectParams":
        return check_streams(self)


def dataset_meta(exp, env) -> dict[str, Any]:
    """What a dataset was collected with; `bc` refuses a dataset that does not fit its env."""
    return {"format": DATASET_FORMAT, "controller": exp.controller.name, "track": getattr(env, "track_set", env.track.name),
            "predict_time": exp.env.predict_time, "horizon": exp.env.horizon, "seed": exp.seed,
            "obs_spec": env.obs_spec}


def collect(exp, env, params: CollectParams, seed: int, stream_envs=None) -> dict[str, np.ndarray]:
    """Roll out the noisy expert; returns obs, expert_path labels and their validity mask.

    `streams: S > 1`: S independent streams of steps / S (seeds drawn from `seed`), each on its own
    env in the worker processes of `stream_envs` (agents.vector.BatchedVectorEnv, one env per
    stream), concatenated in stream order: the numbers depend on S, not on the processes."""
    if params.streams == 1:
        return _collect(exp, env, params, seed)
    check_stream_envs(stream_envs, params.streams, "collect")
    seeds = np.random.default_rng(seed).integers(2**63 - 1, size=params.streams)
    parts = stream_envs.map_groups(_collect_stream, [
        (exp, params.model_copy(update={"steps": n, "streams": 1, "progress_bar": False}), int(s))
        for n, s in zip(split_steps(params.steps, params.streams), seeds)])
    return {k: np.array(sum(int(p[k]) for p in parts)) if k == "episodes"
            else np.concatenate([p[k] for p in parts]) for k in parts[0]}


def check_streams(params):
    """A stage's `streams` (collect, dagger) each get at least one of its `steps`; `params` back."""
    if params.streams > params.steps:
        raise ValueError(f"streams ({params.streams}) must not exceed steps ({params.steps})")
    return params


def check_stream_envs(stream_envs, streams: int, stage: str) -> None:
    """The vector env a stage's streams run in: one group of one env per stream."""
    if stream_envs is None or len(stream_envs.groups) != streams or stream_envs.num_envs != streams:
        raise ValueError(f"{stage} streams {streams}: needs a BatchedVectorEnv of {streams} groups of one env")


def split_steps(steps: int, streams: int) -> list[int]:
    """`steps` as `streams` near-equal parts (the first ones one larger)."""
    return [steps // streams + (i < steps % streams) for i in range(streams)]


def _collect_stream(envs, stop, exp, params: CollectParams, seed: int) -> dict[str, np.ndarray]:
    """One stream, in a worker (BatchedVectorEnv.map_groups: its group is one env)."""
    return _collect(exp, envs.envs[0], params, seed, stop)


def _collect(exp, env, params: CollectParams, seed: int, stop=None) -> dict[str, np.ndarray]:
    """The serial collection (`stop()` True: no new episode)."""
    rng = np.random.default_rng(seed)
    expert = env.controller
    noisy = NoisyController(expert, rng, params.steer_noise)
    env.record_trajectory = True
    future = int(round(exp.env.predict_time * exp.env.planner_hz))  # planning steps in predict_time
    obs_all, lab_all, ok_all, act_all, step_all = [], [], [], [], []
    planner = None
    if params.expert is not None:  # the expert plans offsets from the observation (the policy's view)
        from pwl.core import registry

        planner = registry.make("agent", params.expert, obs_spec=env.obs_spec, action_dim=env.action_space.shape[0],
                                **params.expert_params)
    zero = np.zeros(env.action_space.shape)
    with_speed = env.cfg.env.action == "offsets_speed"  # + a speed entry: the raceline's expert drives full speed
    if with_speed:
        zero[-1] = 1.0
    bar = tqdm(total=params.steps, desc="collect", unit="step",
               disable=None if params.progress_bar else True, dynamic_ncols=True)  # None: off unless a terminal
    episode = 0
    try:
        while sum(len(o) for o in obs_all) < params.steps and not (stop is not None and stop()):
            env.controller = noisy if rng.random() < params.noise_fraction else expert
            obs, _ = env.reset(seed=int(rng.integers(2**31)))
            if planner is not None:
                planner.reset()
            obs_ep, horizons, traj, acts = [], [], [[(env.model.x, env.model.y)]], []
            done, k = False, 0
            while not done:
                obs_ep.append(obs)
                horizons.append(env.horizon_path.copy())
                action = planner.act(obs) if planner is not None else zero
                acts.append(action)
                obs, _, term, trunc, _ = env.step(action)
                traj.append(env.trajectory)
                k += 1
                done = term or trunc or (params.max_episode_steps is not None and k >= params.max_episode_steps)
            labels, valid = expert_path_labels(horizons, traj, future)
            if with_speed:
                labels = np.hstack([labels, np.ones((len(labels), 1))])
            obs_all.append(np.asarray(obs_ep, dtype=np.float32))
            lab_all.append(labels.astype(np.float32))
            ok_all.append(valid)
            act_all.append(np.asarray(acts, dtype=np.float32))
            step_all.append(np.arange(len(obs_ep), dtype=np.int32))
            bar.update(len(obs_ep))
            episode += 1
    finally:
        env.controller = expert
        env.record_trajectory = False
        bar.close()
    n = params.steps
    data = {"obs": np.concatenate(obs_all)[:n], "expert_path": np.concatenate(lab_all)[:n],
            "expert_path_valid": np.concatenate(ok_all)[:n], "episode_step": np.concatenate(step_all)[:n],
            "episodes": np.array(episode)}
    if planner is not None:
        data["expert"] = np.concatenate(act_all)[:n]  # the planner's offsets (its intention; DART noise acts on steering)
    return data


def expert_path_labels(horizons: list[np.ndarray], traj: list[list[tuple[float, float]]],
                       future: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (steps, H) of each horizon path to the path driven over the next `future` steps.

    `traj[0]` is the start pose and `traj[k + 1]` the substep positions driven during step k.
    A label is valid when its whole future window was driven (not cut by the episode's end).
    """
    points = np.array([p for seg in traj for p in seg], dtype=float)
    ends = np.cumsum([len(seg) for seg in traj])  # points up to and including traj[k]
    last = len(traj) - 1
    labels = np.zeros((len(horizons), horizons[0].shape[0]))
    valid = np.zeros(len(horizons), dtype=bool)
    for k, horizon in enumerate(horizons):
        driven = points[ends[k] - 1: ends[min(k + future, last)]]  # from the pose at step k on
        valid[k] = k + future <= last and len(driven) >= 2
        if len(driven) >= 2:
            labels[k] = lateral_offsets(horizon, driven)
    return labels, valid


def save_dataset(path: Path, data: dict[str, np.ndarray], meta: dict) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(meta)), **data)
    atomic_write_bytes(path, buf.getvalue())


def load_dataset(path: Path, expect: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and metadata; with `expect`, every metadata entry but the seed must match."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"dataset not found: {path}")
    with np.load(path, allow_pickle=False) as z:
        if "meta" not in z:
            raise CheckpointError(f"{path}: not a pwl demonstration dataset")
        meta = json.loads(str(z["meta"]))
        data = {k: z[k] for k in z.files if k != "meta"}
    if meta.get("format") != DATASET_FORMAT:
        raise CheckpointError(f"{path}: dataset format {meta.get('format')!r}, expected {DATASET_FORMAT}")
    if expect is not None:
        check_obs_spec(meta["obs_spec"], expect["obs_spec"], f"dataset {path}")
        diff = [f"{k}: dataset {meta.get(k)!r}, experiment {expect[k]!r}"
                for k in ("controller", "track", "predict_time", "horizon") if meta.get(k) != expect[k]]
        if diff:
            raise CheckpointError(f"dataset {path} was collected differently ({'; '.join(diff)})")
    return data, meta




# --------------------------------------------------------------------------- training


class WeightParams(StrictModel):
    """Per-sample loss weights (`train.bc.weight`, `train.dagger.weight`): 1, or 1 + `gain` on the
    samples where the teacher's plan does what the learned planner gets wrong.

    kind none:   every sample weighs 1 (the plain mean; the default).
    kind bend:   1 + gain where the label bends, max_i |label_i| > threshold_m.
    kind replan: 1 + gain where the label changed its plan since the previous planning step of the
                 same episode, max_i |label_i - previous label shifted along the horizon by one
                 planning step| > threshold_m (the first step of an episode: 1).
    kind slow:   1 + gain where the label slows the car (its speed entry, env.action offsets_speed,
                 below 1): the rare states where the teacher follows or brakes (threshold_m unused).
    bend and replan read the H offsets only (not a speed entry). The loss of a minibatch is
    sum(w * per-sample loss) / sum(w); the validation loss stays unweighted."""

    kind: Literal["none", "bend", "replan", "slow"] = "none"
    threshold_m: float = pydantic.Field(0.3, gt=0, le=10)
    gain: float = pydantic.Field(4.0, ge=0, le=1000)


def plan_shift(obs_spec: dict[str, Any]) -> float:
    """How far (in horizon points) the horizon path moves in one planning step: (H - 1) / (planner_hz x
    predict_time) (exact at a constant speed, env.speed; approximate with the raceline's speed profile)."""
    return (int(obs_spec["horizon"]) - 1) / (float(obs_spec["planner_hz"]) * float(obs_spec["predict_time"]))


def replan_size(labels: np.ndarray, episode_step: np.ndarray, shift: float) -> np.ndarray:
    """Per sample: max_i |label_i - previous label at horizon position i + shift| (linear interpolation,
    held at the last point), the previous label being the sample before it when `episode_step` says it is
    the same episode's previous step; 0 on an episode's first step."""
    labels = np.asarray(labels, dtype=float)
    n, h = labels.shape
    out = np.zeros(n)
    if n < 2:
        return out
    pos = np.minimum(np.arange(h) + shift, h - 1)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, h - 1)
    frac = pos - lo
    prev = labels[:-1]
    moved = prev[:, lo] * (1 - frac) + prev[:, hi] * frac  # the previous plan seen one step later
    same = np.asarray(episode_step)[1:] == np.asarray(episode_step)[:-1] + 1
    out[1:] = np.where(same, np.abs(labels[1:] - moved).max(axis=1), 0.0)
    return out


def sample_weights(labels: np.ndarray, params: WeightParams, episode_step: np.ndarray | None = None,
                   shift: float = 0.0, what: str = "train.bc.weight", offsets: int | None = None) -> np.ndarray | None:
    """The per-sample weights of `params` (None for kind none: the unweighted loss). `offsets`: how many of a
    label's entries are offsets (the horizon H; a last entry after them is the speed ratio); None: all."""
    if params.kind == "none":
        return None
    labels = np.asarray(labels, dtype=float)
    h = labels.shape[1] if offsets is None else int(offsets)
    if params.kind == "slow":
        if labels.shape[1] != h + 1:
            raise CheckpointError(f"{what} kind slow weighs the labels that slow the car: needs env.action "
                                  f"offsets_speed (labels of {h} + 1 entries; these have {labels.shape[1]})")
        return np.where(labels[:, h] < 1.0 - 1e-6, 1.0 + params.gain, 1.0).astype(np.float32)
    labels = labels[:, :h]
    if params.kind == "bend":
        size = np.abs(labels).max(axis=1)
    else:
        if episode_step is None:
            raise CheckpointError(f"{what} kind replan needs the episode steps of the demonstrations "
                                  "(episode_step, written by collect since this option): collect them again")
        size = replan_size(labels, episode_step, shift)
    return np.where(size > params.threshold_m, 1.0 + params.gain, 1.0).astype(np.float32)


class NetworkParams(StrictModel):
    """The actor stage `bc` trains (`train.bc.network`): the tanh MLP (`mlp`, 4 x 256, the default) or the
    MLP after a 1-D convolution over the lidar beams (`conv1d`, agents.networks.ConvActor; torch only:
    no PPO fine-tuning, no ONNX export)."""

    kind: Literal["mlp", "conv1d"] = "mlp"
    channels: list[Annotated[int, pydantic.Field(ge=1, le=256)]] = pydantic.Field([8, 16], min_length=1, max_length=6)
    kernel: int = pydantic.Field(5, ge=1, le=31)
    stride: int = pydantic.Field(2, ge=1, le=8)


class BCParams(StrictModel):
    """Stage `bc`: supervised training of the actor on demonstrations."""

    samples: int = pydantic.Field(1_000_000, ge=1, description="training samples (the paper's timesteps)")
    target: Literal["zero", "expert_path", "expert"] = "zero"  # expert: a planner's offsets (collect.expert)
    loss: Literal["l1", "l2"] = "l1"
    lr: float = pydantic.Field(3e-4, gt=0)
    lr_anneal: bool = pydantic.Field(True, description="decay the learning rate linearly to 0")
    batch_size: int = pydantic.Field(256, ge=1)
    val_fraction: float = pydantic.Field(0.1, ge=0, lt=1)
    eval_every: int = pydantic.Field(100_000, ge=1, description="samples between closed-loop evaluations")
    eval_episodes: int = pydantic.Field(3, ge=0)
    dataset: Optional[Path] = None  # default: the preceding collect stage's demos.npz
    init_out_std: float = pydantic.Field(1.0, gt=0, description="output-layer init scale (1: random offsets)")
    weight: WeightParams = WeightParams()  # per-sample loss weights (kind none: the plain mean)
    network: NetworkParams = NetworkParams()  # the actor (mlp, or conv1d over the beams first)
    head: HeadParams = HeadParams()  # offsets (regression) or candidates (a classifier of the lattice's choice)
    progress_bar: bool = True

    @pydantic.model_validator(mode="after")
    def _head_fits(self) -> "BCParams":
        if self.head.kind == "candidates" and (self.target != "expert" or self.network.kind != "mlp"):
            raise ValueError(f"head candidates classifies a planner's offsets with the MLP actor: needs target expert "
                             f"and network kind mlp (has target {self.target}, network {self.network.kind})")
        return self


def closed_loop_eval(env, actor: Actor, episodes: int, seed: int) -> dict[str, float]:
    """Mean return, lap rate and CTE of the deterministic policy from seeded random starts."""
    if episodes == 0:
        return {"eval_return": float("nan"), "eval_lap_rate": float("nan"), "eval_mean_cte_m": float("nan")}
    returns, laps, ctes = [], [], []
    actor.eval()
    with torch.no_grad():
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            total, done = 0.0, False
            while not done:
                action = actor.action(obs)
                obs, r, term, trunc, info = env.step(action)
                total += r
                done = term or trunc
            returns.append(total)
            laps.append(info["episode_stats"]["lap_completed"])
            ctes.append(info["episode_stats"]["mean_cte_m"])
    actor.train()
    return {"eval_return": float(np.mean(returns)), "eval_lap_rate": float(np.mean(laps)),
            "eval_mean_cte_m": float(np.mean(ctes))}


def weighted_loss(pred: torch.Tensor, target: torch.Tensor, w: torch.Tensor, loss: str,
                  smoothing: float = 0.0) -> torch.Tensor:
    """sum_n w_n x mean_i L(pred_ni, target_ni) / sum_n w_n, L = |.| (l1) or (.)^2 (l2); loss ce: sum_n w_n x
    the cross-entropy of the logits pred_n for the class target_n (label smoothing `smoothing`) / sum_n w_n."""
    if loss == "ce":
        per = torch.nn.functional.cross_entropy(pred, target, reduction="none", label_smoothing=smoothing)
    else:
        d = pred - target
        per = (d.abs() if loss == "l1" else d * d).mean(dim=1)
    return (w * per).sum() / w.sum()


def train_bc(actor: Actor, obs: np.ndarray, labels: np.ndarray, params: BCParams, generator: torch.Generator,
             env=None, eval_seed: int = 0, log: CsvLog | None = None,
             weights: np.ndarray | None = None) -> list[dict[str, float]]:
    """Minibatch regression of actor(obs) onto labels for `params.samples` samples (paper eq. 5).

    eq. 5a: pi_hat* = argmin_pi E_{s ~ d_pi*} [L(pi*(s), pi(s))], the expert's demonstrations as the
    data; eq. 5b: with the L1 metric, L = sum_t ||pi*(s_t) - pi(s_t)||_1 (`loss: l1`, the default;
    `l2` is the mean squared error). The labels are the expert's offsets (0 when it tracks the
    waypoints, `expert_path` when they move the horizon path onto the path it drove). `weights` (n,):
    per-sample loss weights (`weighted_loss`; None: the plain mean, `sample_weights`). `head.kind:
    candidates`: `labels` are class indices (n,) (agents.candidates), the loss their cross-entropy."""
    n = len(obs)
    perm = torch.randperm(n, generator=generator)
    n_val = int(round(params.val_fraction * n)) if n > 10 else 0
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    X = torch.as_tensor(obs, dtype=torch.float32)
    classify = params.head.kind == "candidates"
    Y = torch.as_tensor(labels, dtype=torch.long if classify else torch.float32)
    W = None if weights is None else torch.as_tensor(np.asarray(weights), dtype=torch.float32)
    if W is not None and W.shape != (n,):
        raise ValueError(f"weights: expected {n} per-sample weights, got shape {tuple(W.shape)}")
    mean, std = X[train_idx].mean(0), X[train_idx].std(0)
    actor.norm.set(mean.numpy(), std.numpy())
    opt = adam([p for name, p in actor.named_parameters() if name != "log_std"], params.lr)
    loss_fn = torch.nn.functional.l1_loss if params.loss == "l1" else torch.nn.functional.mse_loss
    kind = "ce" if classify else params.loss
    if classify:
        loss_fn = partial(torch.nn.functional.cross_entropy, label_smoothing=params.head.label_smoothing)
    rows: list[dict[str, float]] = []
    seen, next_eval, t0 = 0, params.eval_every, time.perf_counter()
    running, count = 0.0, 0
    bar = tqdm(total=params.samples, desc="bc", unit="sample", unit_scale=True,
               disable=None if params.progress_bar else True,
               dynamic_ncols=True)

    def report():
        val = float("nan")
        if n_val:
            with torch.no_grad():
                val = float(loss_fn(actor(X[val_idx]), Y[val_idx]))
        row = {"samples": seen, "loss": running / count if count else float("nan"), "val_loss": val,
               **(closed_loop_eval(env, actor, params.eval_episodes, eval_seed) if env is not None else {}),
               "wall_time_s": time.perf_counter() - t0}
        rows.append(row)
        if log is not None:
            log.write(row)
        bar.set_postfix(loss=f"{row['loss']:.4f}", val=f"{val:.4f}", laps=row.get("eval_lap_rate", ""))

    report()  # the untrained policy: where the learning curve starts
    order = train_idx[torch.randperm(len(train_idx), generator=generator)]
    pos = 0
    while seen < params.samples:
        if pos >= len(order):
            order, pos = train_idx[torch.randperm(len(train_idx), generator=generator)], 0
        idx = order[pos:pos + params.batch_size]
        pos += len(idx)
        if params.lr_anneal:  # small residual offsets need a small final step size
            opt.param_groups[0]["lr"] = params.lr * max(1.0 - seen / params.samples, 0.0)
        if W is None:
            loss = loss_fn(actor(X[idx]), Y[idx])
        else:
            loss = weighted_loss(actor(X[idx]), Y[idx], W[idx], kind, params.head.label_smoothing)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        seen += len(idx)
        running += loss.item() * len(idx)
        count += len(idx)
        bar.update(len(idx))
        if seen >= next_eval or seen >= params.samples:
            running /= max(count, 1)
            count = 1
            report()
            running, count = 0.0, 0
            next_eval += params.eval_every
    bar.close()
    return rows


