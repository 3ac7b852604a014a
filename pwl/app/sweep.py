"""Sweeps in parallel: the variants of a `sweep:` file in local processes or as Ray tasks.

    python -m pwl.run FILE.yaml --workers 2                      # local processes (default: the free cores)
    python -m pwl.run FILE.yaml --executor ray --address auto    # tasks on a running Ray cluster

Every variant is validated and prepared by `pwl.run` before this module is called. Each variant runs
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
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from pwl.core.threads import limit_threads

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
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_variants))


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

    from pwl.app.run import run_experiment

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
    for exp, ctx in runs:
        result = run_variant(exp, ctx)
        yield result
        if result.code == 130:
            return


def _local(runs, workers: int):
    """Results as variants finish: in this process for one worker, else in a pool of processes.

    The processes are forked (Linux) before the sweep starts any thread, so they inherit the modules
    this process has imported and warmed up (no second import of torch); elsewhere they are spawned.
    """
    if workers == 1:
        return _in_process(runs)
    import multiprocessing

    import pwl.app.evaluate  # noqa: F401  (imported once here, inherited by forked workers)

    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                               initializer=limit_threads)
    futures = {pool.submit(run_variant, exp, ctx, os.getcwd()): (exp, ctx) for exp, ctx in runs}
    return _as_completed(pool, futures)


def _as_completed(pool, futures):
    try:
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield _result(f.result, *futures[f])
    finally:
        for f in futures:
            f.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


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
    root = str(Path(__file__).resolve().parents[2])  # this checkout, ahead of any installed pwl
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
    task = ray.remote(num_cpus=1, max_retries=0)(run_variant)
    todo = list(runs)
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


def run_sweep(runs: list, workers: int | None = None, executor: str = "local", address: str | None = None) -> int:
    """Run prepared (exp, ctx) pairs; 0 if all succeed, 2 if the executor is unusable, 130 if
    interrupted, else 1 naming the failed variants."""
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
    show = any(exp.eval.progress_bar for exp, _ in runs)
    log.info(f"sweep: {len(runs)} variant(s) on {how}; logs in <variant>/run.log")
    failed: list[VariantResult] = []
    start = time.perf_counter()
    try:
        with logging_redirect_tqdm(loggers=[log]), tqdm(total=len(runs), desc="sweep", unit="run", disable=not show,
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
