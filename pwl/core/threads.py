"""Thread settings, in one place (docs/design.md, "Threads").

On 2 shared cores BLAS/OpenMP thread pools make tiny matrix calls 10-100x slower and torch
per-step inference 7-9x slower; parallelism comes from processes. `limit_threads()` runs when
`pwl` is imported (before numpy does heavy work) and in every worker process; processes that use
torch also call `torch.set_num_threads` (agents/ppo.py, pwl/app/pipeline/stages.py).
"""
import os

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; the CPU count where that is unknown)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def limit_threads() -> None:
    """One BLAS/OpenMP thread unless the user set the variables."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
