"""Sweeps in parallel: the variants of a `sweep:` file in local processes or as Ray tasks.

    python -m pwl.run FILE.yaml --workers 2                      # local processes (default: the free cores)
    python -m pwl.run FILE.yaml --executor ray --address auto    # tasks on a running Ray cluster

Every variant is checked (`pwl.app.pipeline.execute.prepare`) before any variant writes: by `pwl.run` for one worker
or Ray, in the worker processes for a local pool (in parallel, `_schedule`). Each variant runs
`run_experiment` into its own folder with one BLAS/torch thread; its stage logs, warnings and progress
bars go to `<folder>/run.log`, and the sweep shows one progress bar over the variants. The result files
do not depend on the executor (same code, same seeds, one thread). A failing variant does not stop the
others: the sweep returns 1 at the end and names the failed variants; Ctrl-C returns 130.

Ray is an optional extra (`pip install -e ".[ray]"`), imported only for `--executor ray`. The driver's
working directory is handed to the tasks, so relative output folders mean the same on a local
cluster; on a multi-node cluster the output folders must be on a shared filesystem.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from pwl.core.threads import limit_threads, usable_cores
from pwl.core.paths import ASSETS

log = logging.getLogger("pwl")
EXECUTORS = ("local", "ray")


class SweepError(RuntimeError):
    """The executor cannot be used (ray not installed, no cluster at the address): exit 2, one line."""


@dataclass
class VariantResult:
    name: str
    out_dir: str
    code: int  # run_experiment's exit code; 1 for an exception
    seconds: float
    error: str = ""


def default_workers(n_variants: int) -> int:
    """The cores this process may use, capped by the number of variants."""
    return max(1, min(usable_cores(), n_variants))


@contextlib.contextmanager
def _variant_output(path: Path):
    """Send the `pwl` log, stdout and stderr (warnings, tqdm bars) of one variant to `path`."""
    logger = logging.getLogger("pwl")
    saved = (logger.handlers[:], logger.level, logger.propagate, sys.stdout, sys.stderr)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        handler = logging.StreamHandler(f)
        handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
        logger.handlers, logger.propagate = [handler], False
        logger.setLevel(logging.INFO)
        sys.stdout = sys.stderr = f
        try:
            yield f
        finally:
            logger.handlers, logger.level, logger.propagate, sys.stdout, sys.stderr = saved


def run_variant(exp, ctx, cwd: str | None = None) -> VariantResult:
    """Run one prepared variant with one thread, its output in `<out_dir>/run.log` (any process)."""
    import torch

    from pwl.app.pipeline.execute import run_experiment

    limit_threads()
    torch.set_num_threads(1)
    previous = os.getcwd()
    if cwd is not None:
        os.chdir(cwd)
    start = time.perf_counter()
    try:
        out_dir = Path(ctx.out_dir)
        try:
            with _variant_output(out_dir / "run.log"):
                try:
                    code, error = run_experiment(exp, ctx), ""
                except Exception as e:  # the variant fails, the sweep goes on
                    traceback.print_exc()
                    code, error = 1, f"{type(e).__name__}: {e}".splitlines()[0]
        except OSError as e:  # the folder itself cannot be written
            code, error = 1, f"{type(e).__name__}: {e}".splitlines()[0]
        if code == 130:
            error = "interrupted"
        elif code and not error:
            error = f"exit code {code}"
        return VariantResult(exp.name, str(out_dir), code, time.perf_counter() - start, error)
    finally:
        os.chdir(previous)


def _in_process(runs):
    """Check the variants `pwl.run` left unchecked, then run them one after the other here."""
    from pwl.app.pipeline.execute import prepare

    runs = [(exp, ctx if ctx is not None else prepare(exp)) for exp, ctx in runs]
    yield None  # every variant passed its checks
    for exp, ctx in runs:
        result = run_variant(exp, ctx)
        yield result
        if result.code == 130:
            return


def _check(exp, cwd: str):
    """`prepare` one variant in a worker: (its RunContext, None), or (None, the error it raised)."""
    import pickle

    from pwl.app.pipeline.config import ConfigError
    from pwl.app.pipeline.errors import describe, error_types
    from pwl.app.pipeline.execute import prepare

    previous = os.getcwd()
    os.chdir(cwd)
    try:
        return prepare(exp), None
    except error_types() as e:  # a bad input: the parent stops the sweep and reports it
        try:
            pickle.dumps(e)
        except Exception:
            e = ConfigError(describe(e).split(": ", 1)[-1])
        return None, e
    except Exception as e:  # a bug: the parent stops the sweep and shows this traceback
        return None, RuntimeError(f"checking {exp.name} failed:\n{traceback.format_exc()}".rstrip())
    finally:
        os.chdir(previous)


def _serve(conn) -> None:
    """A worker process: check or run the variants the parent sends (op, index, exp, ctx, cwd) until None."""
    limit_threads()
    try:
        while (task := conn.recv()) is not None:
            op, i, exp, ctx, cwd = task
            conn.send((op, i, _check(exp, cwd) if op == "check" else run_variant(exp, ctx, cwd)))
    except (KeyboardInterrupt, EOFError, BrokenPipeError):  # Ctrl-C reaches every process; the parent reports it
        pass


class _Worker:
    """One worker process, its pipe and what it is doing: ("check" | "run", variant index) or None."""

    def __init__(self, mp, n: int):
        self.conn, child = mp.Pipe()
        self.proc = mp.Process(target=_serve, args=(child,), name=f"pwl-sweep-{n}")  # not daemonic: PPO forks envs
        self.proc.start()
        child.close()
        self.task: tuple[str, int] | None = None

    def send(self, op: str, i: int, exp, ctx, cwd: str) -> None:
        self.conn.send((op, i, exp, ctx, cwd))
        self.task = (op, i)


def _local(runs, workers: int):
    """Results as variants finish: in this process for one worker, else from `workers` processes
    that check the variants (`prepare`) and run them (see `_schedule`).

    The processes are forked (Linux) before the sweep starts any thread, so they inherit the modules
    this process has imported and warmed up (no second import of torch); elsewhere they are spawned.
    """
    if workers == 1:
        return _in_process(runs)
    import multiprocessing

    import envs.path_env  # noqa: F401  (imported once here, inherited by forked workers)
    import pwl.app.pipeline.evaluate  # noqa: F401

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    mp = multiprocessing.get_context(method)
    return _schedule(runs, [_Worker(mp, n) for n in range(workers)])


def _schedule(runs, pool: list[_Worker]):
    """Check every unchecked variant in the workers first, then run them; yields None once all passed.

    A worker runs the variants it checked itself when it can (the modules their check imported,
    e.g. python-control for LQR, are warm there). While the last checks are still going, an idle
    worker already runs a checked variant whose folder did not exist before the sweep: if a check
    then fails, those runs are stopped and the folders they created removed before the error is
    raised (nothing written, as for a serial check). Results finished before every check passed
    are held back until then.
    """
    from multiprocessing.connection import wait as wait_any

    exps = [exp for exp, _ in runs]
    ctxs = [ctx for _, ctx in runs]
    fresh = [_missing_dirs(Path(exp.output_dir)) for exp in exps]  # what a speculative run may create
    unchecked = [i for i, ctx in enumerate(ctxs) if ctx is None]
    todo = [i for i, ctx in enumerate(ctxs) if ctx is not None]  # checked, not started
    owner: dict[int, _Worker] = {}
    started: set[int] = set()
    held: list[VariantResult] = []
    cwd = os.getcwd()
    all_checked = not unchecked
    try:
        if all_checked:
            yield None
        while unchecked or todo or any(w.task for w in pool):
            for w in [w for w in pool if w.task is None]:
                if unchecked:
                    i, op = unchecked.pop(0), "check"
                else:
                    mine = [i for i in todo if owner.get(i) is w and (all_checked or fresh[i])]
                    allowed = mine or [i for i in todo if all_checked or fresh[i]]
                    if not allowed:
                        continue
                    i, op = allowed[0], "run"
                    todo.remove(i)
                    started.add(i)
                try:
                    w.send(op, i, exps[i], ctxs[i] if op == "run" else None, cwd)
                except OSError:  # it died while idle: the variant waits for another worker
                    pool.remove(w)
                    started.discard(i)
                    (unchecked if op == "check" else todo).insert(0, i)
            busy = [w for w in pool if w.task]
            if not busy:  # every worker died: the variants left fail
                for i in todo + unchecked:
                    yield VariantResult(exps[i].name, str(exps[i].output_dir), 1, float("nan"), "no worker process left")
                break
            ready = wait_any([w.conn for w in busy] + [w.proc.sentinel for w in busy])
            for w in busy:
                if w.conn not in ready and w.proc.sentinel not in ready:
                    continue
                (op, i), w.task = w.task, None
                try:
                    _, _, payload = w.conn.recv()
                except (EOFError, OSError):  # the process died (killed, out of memory, a crash in C)
                    pool.remove(w)
                    w.proc.join()
                    payload = VariantResult(exps[i].name, str(exps[i].output_dir), 1, float("nan"),
                                            f"worker process died (exit code {w.proc.exitcode})")
                    if op == "check":
                        ctxs[i] = "failed"
                if op == "check" and ctxs[i] is None:
                    ctx, error = payload
                    if error is not None:
                        _stop(pool, [exps[i] for i in started], fresh)
                        raise error
                    ctxs[i], owner[i] = ctx, w
                    todo.append(i)
                    todo.sort()
                elif isinstance(payload, VariantResult):
                    held.append(payload)
                if not all_checked and not unchecked and not any(w.task and w.task[0] == "check" for w in pool):
                    all_checked = True
                    yield None
                if all_checked:
                    yield from held
                    held.clear()
    finally:  # done, Ctrl-C (the workers had it too) or the sweep stopped: their current variants end first
        _shutdown(pool, wait=True)


def _missing_dirs(folder: Path) -> list[Path]:
    """`folder` and its parents that do not exist yet, deepest first (empty if `folder` exists)."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing


def _stop(pool: list[_Worker], started: list, fresh: list) -> None:
    """A check failed: stop the workers now and remove what the runs already started created."""
    import shutil
    import signal

    for w in pool:
        if w.task and w.task[0] == "run" and w.proc.is_alive():
            os.kill(w.proc.pid, signal.SIGINT)  # the run ends as on Ctrl-C (envs closed)
    _shutdown(pool, wait=False)
    for missing in fresh:
        if missing and any(Path(exp.output_dir) == missing[0] for exp in started):
            shutil.rmtree(missing[0], ignore_errors=True)
            for parent in missing[1:]:  # folders created on the way, if nothing else is in them
                with contextlib.suppress(OSError):
                    parent.rmdir()


def _shutdown(pool: list[_Worker], wait: bool) -> None:
    """Tell the workers to stop; wait for their current variant (`wait`) or give them 10 s, then kill."""
    for w in pool:
        with contextlib.suppress(OSError):
            w.conn.send(None)
    for w in pool:
        w.proc.join(None if wait else 10)
        if w.proc.is_alive():
            w.proc.kill()
            w.proc.join()
        w.conn.close()
    pool.clear()


def _result(get, exp, ctx) -> VariantResult:
    try:
        return get()
    except Exception as e:  # the worker process died, or the task could not run
        return VariantResult(exp.name, str(ctx.out_dir), 1, float("nan"), f"{type(e).__name__}: {e}".splitlines()[0])


def _listening(address: str, timeout: float = 5.0) -> bool:
    """Whether something accepts TCP connections at HOST:PORT (or ray://HOST:PORT); True for `auto`."""
    import socket

    host, _, port = address.split("://", 1)[-1].rpartition(":")
    if not port.isdigit():
        return True  # `auto` or a form ray resolves itself
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
        return True
    except OSError:
        return False


def connect_ray(address: str | None, workers: int | None):
    """Import ray and connect (SweepError with one line if it is not installed or not reachable)."""
    try:
        import ray
    except ImportError:
        raise SweepError('--executor ray needs the ray extra: pip install -e ".[ray]"') from None
    if ray.is_initialized():  # e.g. a test or a notebook started it
        return ray, False
    if address and not _listening(address):  # ray.init would retry for minutes
        raise SweepError(f"cannot connect to a Ray cluster at {address}: nothing answers there")
    root = str(ASSETS.parent)  # this checkout, ahead of any installed pwl
    env = {"PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
           "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    kwargs = {} if address else {"num_cpus": workers}  # no address: a Ray instance of our own
    try:
        ray.init(address=address or "local", runtime_env={"env_vars": env}, log_to_driver=False, logging_level=logging.ERROR,
                 **kwargs)
    except Exception as e:
        where = f" at {address}" if address else ""
        why = (str(e).splitlines() or [type(e).__name__])[0].strip("'\"")
        raise SweepError(f"cannot connect to a Ray cluster{where}: {why}") from None
    return ray, True


def _ray(runs, ray, workers: int | None):
    """Results as Ray tasks finish; at most `workers` in flight if given (else the cluster decides)."""
    from pwl.app.pipeline.execute import prepare

    todo = [(exp, ctx if ctx is not None else prepare(exp)) for exp, ctx in runs]  # checked here, the driver
    yield None
    task = ray.remote(num_cpus=1, max_retries=0)(run_variant)
    refs: dict = {}
    try:
        while todo or refs:
            while todo and (workers is None or len(refs) < workers):
                exp, ctx = todo.pop(0)
                refs[task.remote(exp, ctx, os.getcwd())] = (exp, ctx)
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                yield _result(lambda: ray.get(ref), *refs.pop(ref))
    finally:
        for ref in refs:
            ray.cancel(ref, force=True)


def run_sweep(runs: list, workers: int | None = None, executor: str = "local", address: str | None = None,
              debug: bool = False) -> int:
    """Run (exp, ctx) pairs, checking first those whose ctx is None (`prepare`, in the local workers);
    0 if all succeed, 2 if the executor is unusable or a check fails (one line, nothing written),
    130 if interrupted, else 1 naming the failed variants."""
    from pwl.app.pipeline.errors import error_types, report

    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}")
    ray = None
    try:
        if executor == "ray":
            ray, owned = connect_ray(address, workers)
            results = _ray(runs, ray, workers)
            how = f"Ray tasks ({address or 'local instance'})"
        else:
            workers = workers or default_workers(len(runs))
            results = _local(runs, min(workers, len(runs)))
            how = f"{min(workers, len(runs))} local worker(s)"
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    failed: list[VariantResult] = []
    try:
        try:
            next(results)  # every variant passed its checks
        except error_types() as e:  # raised by a check in a worker; what its runs began is removed
            if debug:
                raise
            return report(e)
        show = any(exp.eval.progress_bar for exp, _ in runs)
        log.info(f"sweep: {len(runs)} variant(s) on {how}; logs in <variant>/run.log")
        start = time.perf_counter()
        with logging_redirect_tqdm(loggers=[log]), tqdm(total=len(runs), desc="sweep", unit="run",
                                                        disable=None if show else True,
                                                        dynamic_ncols=True) as bar:
            for r in results:
                bar.update(1)
                if r.code:
                    failed.append(r)
                    log.info(f"[{r.name}] FAILED ({r.error}); see {Path(r.out_dir) / 'run.log'}")
                else:
                    log.info(f"[{r.name}] done in {r.seconds:.1f} s -> {r.out_dir}")
                bar.set_postfix(failed=len(failed))
                if r.code == 130:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        print("sweep interrupted; finished variants keep their results", file=sys.stderr)
        return 130
    finally:
        results.close()
        if ray is not None and owned:
            ray.shutdown()
    log.info(f"sweep: {len(runs) - len(failed)}/{len(runs)} variant(s) done in {time.perf_counter() - start:.1f} s")
    if failed:
        names = ", ".join(f"{r.name} ({r.error})" for r in failed)
        print(f"sweep: {len(failed)} of {len(runs)} variant(s) failed: {names}", file=sys.stderr)
        return 1
    return 0
