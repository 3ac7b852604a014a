"""Vector envs for PPO: `sync`, gymnasium's `async`, and `batched` (W processes, shared memory).

gymnasium's `AsyncVectorEnv` runs one env per process: every step costs each env a pipe round trip
and a process wake-up, and the parent merges the N info dicts. `BatchedVectorEnv` splits the N
envs into groups (contiguous slices, `env_groups`) hosted by one worker per free core; each group
is a `SyncVectorEnv` (so NEXT_STEP autoreset, seeding and info batching are gymnasium's own) that
writes observations, rewards and end flags into shared memory; the pipe carries the command and,
at episode ends, the infos. `map_groups(fn, args)` runs `fn` on each group's vector env inside
its worker: PPO's rollout (agents/rollout.py `run_group`) acts and steps a whole rollout there,
each worker on its own, with no round trip to the trainer per step; `abort()` asks a running
`fn` to stop. Env i is the same env, seeded the same way (`seed + i`), as in a `SyncVectorEnv` of
all N: the two give identical rollouts (tested).

`vector: auto` picks `batched` when more than one core is free (`free_cores`), else `sync`.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from multiprocessing import connection as mp_connection
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from threadpoolctl import threadpool_limits

from pwl.core.threads import usable_cores

try:  # gymnasium depends on cloudpickle: env factories may be closures or lambdas
    import cloudpickle
except ImportError:  # pragma: no cover
    cloudpickle = None


def free_cores(window_s: float = 0.2) -> float:
    """Cores not busy right now: usable cores x the idle share of /proc/stat over `window_s`.

    The load average would lag by minutes (a job that just finished still counts); where
    /proc/stat is missing, usable cores minus the 1-minute load average.
    """
    cores = usable_cores()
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
                    workers: int | None = None, groups: int | None = None) -> gym.vector.VectorEnv:
    """`sync`, `async` (gymnasium, one process per env, shared memory), `batched` or `auto`.

    All in gymnasium's NEXT_STEP autoreset mode (handled by the trainer). `workers` (batched):
    processes, default the free cores (at least 2, at most one per env or per group); `groups`
    (batched): env slices, each a SyncVectorEnv in a worker (default one per worker).
    """
    cores = free_cores() if vector == "auto" or (vector == "batched" and workers is None) else None  # 0.2 s: once
    if vector == "auto":
        vector = "batched" if len(env_fns) > 1 and cores > 1.0 else "sync"
    if vector == "async":
        return AsyncVectorEnv(list(env_fns), shared_memory=True, context="spawn")
    if vector == "batched":
        if workers is None:
            workers = max(2, int(cores))
        return BatchedVectorEnv(env_fns, workers=workers, groups=groups)  # at most one worker per group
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


def _plain(state):
    """A bit generator's state with its numpy arrays as lists (a weights_only checkpoint holds it)."""
    if isinstance(state, dict):
        return {k: _plain(v) for k, v in state.items()}
    if isinstance(state, np.ndarray):
        return {"ndarray": state.tolist(), "dtype": state.dtype.str}
    return int(state) if isinstance(state, np.integer) else state


def _numpy(state):
    if isinstance(state, dict):
        if set(state) == {"ndarray", "dtype"}:
            return np.array(state["ndarray"], dtype=np.dtype(state["dtype"]))
        return {k: _numpy(v) for k, v in state.items()}
    return state


def rng_state(generator: np.random.Generator) -> dict:
    """A generator's bit-generator state in plain Python (lists for numpy arrays): `generator_from_state`."""
    return _plain(generator.bit_generator.state)


def env_rng_states(envs: gym.vector.VectorEnv) -> list[dict]:
    """Every env's `np_random` state (`rng_state`)."""
    return [rng_state(g) for g in envs.get_attr("np_random")]


def generator_from_state(state: dict) -> np.random.Generator:
    bitgen = getattr(np.random, state["bit_generator"])()
    bitgen.state = _numpy(state)
    return np.random.Generator(bitgen)


def set_env_rng_states(envs: gym.vector.VectorEnv, states: list[dict]) -> None:
    """Give every env a `np_random` in state `states[i]` (`env_rng_states`)."""
    envs.set_attr("np_random", [generator_from_state(st) for st in states])


def slice_infos(infos: dict, lo: int, hi: int) -> dict:
    """Envs lo..hi-1 of a batched info dict (gymnasium's `_key` masks and nested dicts included)."""
    return {k: slice_infos(v, lo, hi) if isinstance(v, dict) else v[lo:hi] for k, v in infos.items()}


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


def _worker(payload: bytes, groups: list[tuple[int, int]], pipe, parent_pipe, bufs: dict) -> None:
    """Host each of `groups` (env slices lo..hi-1) as its own SyncVectorEnv and run the trainer's
    commands: `step` (every group: results into shared memory, infos through the pipe), `map` (a
    function of each named group's env, its results through the pipe; it may poll the shared abort
    flag), reset and attributes (all the worker's groups, concatenated in env order), close. An
    exception is sent to the trainer and ends the worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the trainer checkpoints on Ctrl-C and closes us
    parent_pipe.close()
    threadpool_limits(1)  # one core per worker: a BLAS thread pool would only spin on the other workers' cores
    abort = bufs["abort"]
    envs = {}
    try:
        env_fns = cloudpickle.loads(payload) if cloudpickle is not None else payload
        views = {k: _view(*bufs[k]) for k in ("obs", "act", "rew", "term", "trunc")}
        for g, (lo, hi) in groups:  # copy=False: the results are copied into shared memory
            envs[g] = (SyncVectorEnv(env_fns[lo:hi], copy=False), {k: v[lo:hi] for k, v in views.items()})
        sizes = [hi - lo for _, (lo, hi) in groups]
        while True:
            cmd, data = pipe.recv()
            if cmd == "step":
                infos = {}
                for g, (vec, out) in envs.items():
                    o, r, te, tr, infos[g] = vec.step(out["act"].copy(), infos=data)
                    out["obs"][:], out["rew"][:], out["term"][:], out["trunc"][:] = o, r, te, tr
                pipe.send((True, infos))
            elif cmd == "map":
                fn, args = data
                pipe.send((True, {g: fn(envs[g][0], lambda: abort.value != 0, *a) for g, a in args.items()}))
            elif cmd == "reset":
                infos = []
                options = data["options"]
                mask = None if options is None else options.get("reset_mask")
                for g, (lo, hi) in groups:
                    vec, out = envs[g]
                    seed = data["seed"]
                    seed = seed + lo if isinstance(seed, int) else (None if seed is None else seed[lo:hi])
                    if mask is not None:  # gymnasium's reset_mask, this group's part (none: the group is left)
                        if not mask[lo:hi].any():
                            infos.append({})
                            continue
                        options = {**data["options"], "reset_mask": np.array(mask[lo:hi])}
                    o, info = vec.reset(seed=seed, options=options)
                    out["obs"][:] = o
                    infos.append(info)
                pipe.send((True, merge_infos(infos, sizes)))
            elif cmd == "get_attr":
                pipe.send((True, [v for g, _ in groups for v in envs[g][0].get_attr(data)]))
            elif cmd == "set_attr":
                name, values = data
                for g, (lo, hi) in groups:
                    envs[g][0].set_attr(name, values[lo:hi] if isinstance(values, list) else values)
                pipe.send((True, None))
            elif cmd == "close":
                pipe.send((True, None))
                break
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception:  # noqa: BLE001  (sent to the parent, which raises it)
        pipe.send((False, traceback.format_exc()))
    finally:
        for vec, _ in envs.values():
            vec.close()


def env_groups(num_envs: int, groups: int) -> list[tuple[int, int]]:
    """`groups` contiguous env slices (lo, hi) of near-equal size (fewer if there are fewer envs)."""
    bounds = np.linspace(0, num_envs, min(groups, num_envs) + 1).round().astype(int)
    return [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]


class BatchedVectorEnv(gym.vector.VectorEnv):
    """N envs in `groups` env slices (default one per worker) hosted by `workers` processes; see the
    module docstring. `map_groups(fn, args)` runs a function of each group's envs in its worker."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], workers: int = 2, context: str = "spawn",
                 groups: int | None = None):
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
                      "trunc": (ctx.RawArray("b", n), np.bool_, (n,)),
                      "abort": ctx.RawValue("b", 0)}
        self._obs, self._act, self._rew, self._term, self._trunc = (
            _view(*self._bufs[k]) for k in ("obs", "act", "rew", "term", "trunc"))
        self.groups = env_groups(n, groups if groups is not None else workers)
        hosts = env_groups(len(self.groups), workers)  # contiguous runs of groups per worker
        self._slices = [(self.groups[a][0], self.groups[b - 1][1]) for a, b in hosts]
        self._host = [w for w, (a, b) in enumerate(hosts) for _ in range(a, b)]  # group -> worker
        payload = cloudpickle.dumps(list(env_fns)) if cloudpickle is not None else list(env_fns)
        self._pipes, self._procs = [], []
        for (a, b), (lo, hi) in zip(hosts, self._slices):
            parent, child = ctx.Pipe()
            mine = [(g, self.groups[g]) for g in range(a, b)]
            proc = ctx.Process(target=_worker, args=(payload, mine, child, parent, self._bufs), daemon=True,
                               name=f"pwl-envs-{lo}-{hi - 1}")
            proc.start()
            child.close()
            self._pipes.append(parent)
            self._procs.append(proc)
        self._closed = False
        self._broken: str | None = None  # after a worker failed: the pipes may hold unread answers

    @property
    def num_workers(self) -> int:
        return len(self._slices)

    # ---- commands to every worker (each picks its groups' part of `data`)
    def _call(self, cmd: str, data: Any) -> list:
        """Send every worker the same command; their answers in worker order."""
        return self._run([(cmd, data)] * len(self._pipes))

    def _run(self, messages: list) -> list:
        """Send worker w messages[w]; their answers in worker order, read as they arrive. On a worker's
        failure the others are asked to abort a running `map` and the error is raised once every
        worker has answered; the env then refuses all but close (a dead worker's pipe is out of step)."""
        if self._broken:
            raise RuntimeError(f"this vector env is unusable after a worker failed ({self._broken})")
        waiting, answers, errors = {}, {}, []
        for w, (pipe, message) in enumerate(zip(self._pipes, messages)):
            try:
                pipe.send(message)
                waiting[pipe] = w
            except ConnectionError:  # BrokenPipeError too: it died before
                errors.append(RuntimeError("a vector-env worker died"))
        while waiting:
            for pipe in mp_connection.wait(list(waiting)):
                w = waiting.pop(pipe)
                try:
                    answers[w] = self._recv(pipe)
                except RuntimeError as e:
                    errors.append(e)
                    self.abort()
        if errors:
            self._broken = str(errors[0]).splitlines()[0]
            raise errors[0]
        return [answers[w] for w in range(len(self._pipes))]

    @staticmethod
    def _recv(pipe):
        try:
            ok, payload = pipe.recv()
        except (EOFError, ConnectionError):
            raise RuntimeError("a vector-env worker died") from None
        if not ok:
            raise RuntimeError(f"vector-env worker failed:\n{payload}")
        return payload

    def _sizes(self) -> list[int]:
        return [hi - lo for lo, hi in self._slices]

    # ---- a function of each group's envs, in its worker
    def map_groups(self, fn: Callable, args: Sequence[tuple]) -> list:
        """[fn(group g's SyncVectorEnv, stop, *args[g]) for every group g], each run in its worker
        (the workers in parallel, a worker's groups one after the other). `fn` must pickle (a module's
        function; the arguments go through the pipe's pickler, which moves torch tensors to shared
        memory: send a module's weights as numpy arrays or bytes); `stop()` turns True once `abort()`
        is called (or a worker fails). The shared observation/reward buffers are not written."""
        if len(args) != len(self.groups):
            raise ValueError(f"map_groups: {len(args)} argument tuples for {len(self.groups)} groups")
        self._bufs["abort"].value = 0
        answers = self._run([("map", (fn, {g: tuple(args[g]) for g in range(len(self.groups)) if self._host[g] == w}))
                             for w in range(len(self._pipes))])
        results = {g: out for answer in answers for g, out in answer.items()}
        return [results[g] for g in range(len(self.groups))]

    def abort(self) -> None:
        """Ask the `map_groups` function running in the workers to stop (safe in a signal handler)."""
        self._bufs["abort"].value = 1

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """gymnasium's reset, `options={"reset_mask": mask}` included (only the envs where `mask` is True)."""
        seed = list(seed) if seed is not None and not isinstance(seed, int) else seed
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) "
                                 f"with a True, got {mask!r}")
        infos = self._call("reset", {"seed": seed, "options": options})
        return self._obs.copy(), merge_infos(infos, self._sizes())

    def step(self, actions, infos: str = "all"):
        """gymnasium's step (each worker steps its groups); `infos="ends"`: only the infos of the envs
        whose step ended an episode (what PPO reads: `lap_completed`, `episode_stats`), so most steps
        pickle no info at all."""
        self._act[:] = np.asarray(actions, dtype=self._act.dtype).reshape(self._act.shape)
        parts = {g: info for part in self._call("step", infos) for g, info in part.items()}
        return (self._obs.copy(), self._rew.copy(), self._term.copy(), self._trunc.copy(),
                merge_infos([parts[g] for g in range(len(self.groups))], [hi - lo for lo, hi in self.groups]))

    def get_attr(self, name: str) -> tuple:
        return tuple(v for part in self._call("get_attr", name) for v in part)

    def set_attr(self, name: str, values: Any) -> None:
        if isinstance(values, (list, tuple)):
            if len(values) != self.num_envs:
                raise ValueError(f"set_attr {name!r}: {len(values)} values for {self.num_envs} envs")
            values = list(values)
        self._call("set_attr", (name, values))

    def close_extras(self, **kwargs: Any) -> None:
        if self._closed:
            return
        self._closed = True
        self.abort()  # a `map` still running (the trainer left on an exception) stops within a step
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
                if pipe.poll(5.0):
                    pipe.recv()
            except Exception:  # noqa: BLE001  (a dead worker, or a half-read answer after a second Ctrl-C)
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
