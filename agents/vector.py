"""Vector envs for PPO: `sync`, gymnasium's `async`, and `batched` (W processes x k envs, shared memory).

gymnasium's `AsyncVectorEnv` runs one env per process: every step costs each env a pipe round trip
and a process wake-up, and the parent merges the N info dicts. `BatchedVectorEnv` starts one worker
per free core; each steps its k envs with a `SyncVectorEnv` (so NEXT_STEP autoreset, seeding and
info batching are gymnasium's own) and writes observations, rewards and end flags into shared
memory; the pipe carries the command and the worker's already-batched info dict. Env i is the
same env, seeded the same way (`seed + i`), as in a `SyncVectorEnv` of all N: the two give
identical rollouts (tested), the batched one on several cores.

`vector: auto` picks `batched` when more than one core is free (`free_cores`), else `sync`.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

try:  # gymnasium depends on cloudpickle: env factories may be closures or lambdas
    import cloudpickle
except ImportError:  # pragma: no cover
    cloudpickle = None


def free_cores(window_s: float = 0.2) -> float:
    """Cores not busy right now: usable cores x the idle share of /proc/stat over `window_s`.

    The load average would lag by minutes (a job that just finished still counts); where
    /proc/stat is missing, usable cores minus the 1-minute load average.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        i0, t0 = _idle_total()
        time.sleep(window_s)
        i1, t1 = _idle_total()
        idle = (i1 - i0) / max(t1 - t0, 1)
        return cores * min(max(idle, 0.0), 1.0)
    except (OSError, ValueError, IndexError):
        return max(cores - os.getloadavg()[0], 0.0)


def _idle_total() -> tuple[int, int]:
    """(idle + iowait, total) jiffies of all CPUs from /proc/stat (guest time is inside user time)."""
    with open("/proc/stat") as f:
        vals = [int(v) for v in f.readline().split()[1:]]
    return vals[3] + vals[4], sum(vals[:8])


def make_vector_env(env_fns: Sequence[Callable[[], gym.Env]], vector: str = "sync",
                    workers: int | None = None) -> gym.vector.VectorEnv:
    """`sync`, `async` (gymnasium, one process per env, shared memory), `batched` or `auto`.

    All in gymnasium's NEXT_STEP autoreset mode (handled by the trainer). `workers` (batched):
    processes, default the free cores (at least 2, at most one per env).
    """
    cores = free_cores() if vector == "auto" or (vector == "batched" and workers is None) else None  # 0.2 s: once
    if vector == "auto":
        vector = "batched" if len(env_fns) > 1 and cores > 1.0 else "sync"
    if vector == "async":
        return AsyncVectorEnv(list(env_fns), shared_memory=True, context="spawn")
    if vector == "batched":
        if workers is None:
            workers = max(2, int(cores))
        return BatchedVectorEnv(env_fns, workers=min(workers, len(env_fns)))
    return SyncVectorEnv(list(env_fns))


class RaggedInfos:
    """gymnasium's `_add_info`, except that an info array whose shape differs between envs (the
    obstacles of a 2-box and a 4-box episode) turns its key into an object array of per-env arrays
    instead of failing to broadcast (gymnasium 1.x sizes a key's batch from the first env's value)."""

    def _add_info(self, vector_infos: dict[str, Any], env_info: dict[str, Any], env_num: int) -> dict[str, Any]:
        for key, value in env_info.items():
            have = vector_infos.get(key)
            if (isinstance(value, np.ndarray) and isinstance(have, np.ndarray) and have.dtype != object
                    and have.shape[1:] != value.shape):
                vector_infos[key] = _object_rows(have, vector_infos.get(f"_{key}"))
        return super()._add_info(vector_infos, env_info, env_num)


class SyncVectorEnv(RaggedInfos, gym.vector.SyncVectorEnv):
    """gymnasium's SyncVectorEnv with `RaggedInfos`; `step(actions, infos="ends")` batches only the
    infos of the envs whose step ended an episode (gymnasium sets env i's end flags before it
    batches env i's info)."""

    _ends_only = False

    def step(self, actions, infos: str = "all"):
        self._ends_only = infos == "ends"
        try:
            return super().step(actions)
        finally:
            self._ends_only = False

    def _add_info(self, vector_infos: dict[str, Any], env_info: dict[str, Any], env_num: int) -> dict[str, Any]:
        if self._ends_only and not (self._terminations[env_num] or self._truncations[env_num]):
            return vector_infos
        return super()._add_info(vector_infos, env_info, env_num)


class AsyncVectorEnv(RaggedInfos, gym.vector.AsyncVectorEnv):
    """gymnasium's AsyncVectorEnv with `RaggedInfos` (infos are batched in the parent)."""


def step_ended_infos(envs: gym.vector.VectorEnv, actions: np.ndarray):
    """`envs.step(actions)` with only the infos of the envs whose step ended an episode where the
    vector env can leave the others out (sync, batched: no per-step info batching, pickling, merging);
    all infos otherwise. What PPO reads (`lap_completed`, `episode_stats`) is the same either way."""
    if isinstance(envs, (SyncVectorEnv, BatchedVectorEnv)):
        return envs.step(actions, infos="ends")
    return envs.step(actions)


def _object_rows(batch: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """(n,) object array of the rows of `batch` (None where `mask` says the env had no value)."""
    out = np.full(len(batch), None, dtype=object)
    for i in range(len(batch)) if mask is None else np.flatnonzero(mask):
        out[i] = batch[i]
    return out


def merge_infos(parts: list[dict], sizes: list[int]) -> dict:
    """Concatenate the batched info dicts of consecutive env slices (gymnasium's `_key` masks too)."""
    n, starts = sum(sizes), np.cumsum([0, *sizes])
    out: dict[str, Any] = {}
    keys = list(dict.fromkeys(k for part in parts for k in part))
    for key in keys:
        first = next(part[key] for part in parts if key in part)
        if isinstance(first, dict):
            out[key] = merge_infos([part.get(key, {}) for part in parts], sizes)
            continue
        arrays = [np.asarray(part[key]) for part in parts if key in part]
        if any(a.dtype == object or a.shape[1:] != arrays[0].shape[1:] for a in arrays):
            full = np.full(n, None, dtype=object)  # ragged (per-env shapes differ): one object per env
            for part, lo, hi in zip(parts, starts[:-1], starts[1:]):
                if key in part:
                    rows = _object_rows(np.asarray(part[key]), part.get(f"_{key}"))
                    full[lo:hi] = rows
        else:
            full = np.zeros((n, *arrays[0].shape[1:]), dtype=np.result_type(*arrays))
            for part, lo, hi in zip(parts, starts[:-1], starts[1:]):
                if key in part:
                    full[lo:hi] = part[key]
        out[key] = full
    return out


def _shared(ctx, space: gym.spaces.Box, n: int):
    dtype = np.dtype(space.dtype)
    return ctx.RawArray("b", n * int(np.prod(space.shape)) * dtype.itemsize), dtype, (n, *space.shape)


def _view(buf, dtype, shape) -> np.ndarray:
    return np.frombuffer(buf, dtype=dtype).reshape(shape)


def _worker(payload: bytes, lo: int, hi: int, pipe, parent_pipe, bufs: dict) -> None:
    """Step envs lo..hi-1 as one SyncVectorEnv; results into shared memory, infos through the pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the trainer checkpoints on Ctrl-C and closes us
    parent_pipe.close()
    envs = None
    try:
        env_fns = cloudpickle.loads(payload) if cloudpickle is not None else payload
        envs = SyncVectorEnv(env_fns[lo:hi], copy=False)  # the results are copied into shared memory
        obs, act = (_view(*bufs[k])[lo:hi] for k in ("obs", "act"))
        rew, term, trunc = (_view(*bufs[k])[lo:hi] for k in ("rew", "term", "trunc"))
        while True:
            cmd, data = pipe.recv()
            if cmd == "step":
                o, r, te, tr, info = envs.step(act.copy(), infos=data)
                obs[:], rew[:], term[:], trunc[:] = o, r, te, tr
                pipe.send((True, info))
            elif cmd == "reset":
                o, info = envs.reset(seed=data["seed"], options=data["options"])
                obs[:] = o
                pipe.send((True, info))
            elif cmd == "get_attr":
                pipe.send((True, envs.get_attr(data)))
            elif cmd == "set_attr":
                envs.set_attr(*data)
                pipe.send((True, None))
            elif cmd == "close":
                pipe.send((True, None))
                break
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception:  # noqa: BLE001  (sent to the parent, which raises it)
        pipe.send((False, traceback.format_exc()))
    finally:
        if envs is not None:
            envs.close()


class BatchedVectorEnv(gym.vector.VectorEnv):
    """N envs in `workers` processes of ~N/workers envs each; see the module docstring."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], workers: int = 2, context: str = "spawn"):
        self.num_envs = len(env_fns)
        dummy = env_fns[0]()  # the spaces (gymnasium's AsyncVectorEnv does the same)
        self.single_observation_space, self.single_action_space = dummy.observation_space, dummy.action_space
        self.metadata = dict(getattr(dummy, "metadata", {}), autoreset_mode=AutoresetMode.NEXT_STEP)
        self.render_mode = None
        dummy.close()
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        ctx = mp.get_context(context)
        n = self.num_envs
        self._bufs = {"obs": _shared(ctx, self.single_observation_space, n),
                      "act": _shared(ctx, self.single_action_space, n),
                      "rew": (ctx.RawArray("d", n), np.float64, (n,)),
                      "term": (ctx.RawArray("b", n), np.bool_, (n,)),
                      "trunc": (ctx.RawArray("b", n), np.bool_, (n,))}
        self._obs, self._act, self._rew, self._term, self._trunc = (
            _view(*self._bufs[k]) for k in ("obs", "act", "rew", "term", "trunc"))
        bounds = np.linspace(0, n, workers + 1).round().astype(int)
        self._slices = [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]
        payload = cloudpickle.dumps(list(env_fns)) if cloudpickle is not None else list(env_fns)
        self._pipes, self._procs = [], []
        for lo, hi in self._slices:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(payload, lo, hi, child, parent, self._bufs), daemon=True,
                               name=f"pwl-envs-{lo}-{hi - 1}")
            proc.start()
            child.close()
            self._pipes.append(parent)
            self._procs.append(proc)
        self._closed = False

    @property
    def num_workers(self) -> int:
        return len(self._slices)

    # ---- commands to every worker
    def _call(self, cmd: str, datas: list) -> list:
        for pipe, data in zip(self._pipes, datas):
            pipe.send((cmd, data))
        results = []
        for pipe in self._pipes:
            try:
                ok, payload = pipe.recv()
            except EOFError:
                raise RuntimeError("a vector-env worker died") from None
            if not ok:
                raise RuntimeError(f"vector-env worker failed:\n{payload}")
            results.append(payload)
        return results

    def _sizes(self) -> list[int]:
        return [hi - lo for lo, hi in self._slices]

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + lo for lo, _ in self._slices]
        else:
            seeds = [list(seed[lo:hi]) for lo, hi in self._slices]
        infos = self._call("reset", [{"seed": s, "options": options} for s in seeds])
        return self._obs.copy(), merge_infos(infos, self._sizes())

    def step(self, actions, infos: str = "all"):
        """gymnasium's step; `infos="ends"`: only the infos of the envs whose step ended an episode
        (what PPO reads: `lap_completed`, `episode_stats`), so most steps pickle no info at all."""
        self._act[:] = np.asarray(actions, dtype=self._act.dtype).reshape(self._act.shape)
        infos = self._call("step", [infos] * len(self._slices))
        return (self._obs.copy(), self._rew.copy(), self._term.copy(), self._trunc.copy(),
                merge_infos(infos, self._sizes()))

    def get_attr(self, name: str) -> tuple:
        return tuple(v for part in self._call("get_attr", [name] * len(self._slices)) for v in part)

    def set_attr(self, name: str, values: Any) -> None:
        if isinstance(values, (list, tuple)):
            if len(values) != self.num_envs:
                raise ValueError(f"set_attr {name!r}: {len(values)} values for {self.num_envs} envs")
            datas = [(name, list(values[lo:hi])) for lo, hi in self._slices]
        else:
            datas = [(name, values)] * len(self._slices)
        self._call("set_attr", datas)

    def close_extras(self, **kwargs: Any) -> None:
        if self._closed:
            return
        self._closed = True
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
                if pipe.poll(5.0):
                    pipe.recv()
            except (OSError, EOFError, BrokenPipeError):
                pass
        for proc in self._procs:
            proc.join(timeout=5.0)
            if proc.is_alive():
                proc.terminate()
        for pipe in self._pipes:
            pipe.close()

    def __del__(self):
        if not getattr(self, "_closed", True):
            self.close()
