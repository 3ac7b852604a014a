"""pwl: planning with learning for an F1TENTH-scale car (paper: Zhou et al., BC + PPO path planning).

Importing `pwl` registers the gymnasium env `pwl/PathPlanning-v0`.
"""
import os as _os

# Tiny matrices on 2 shared cores: BLAS/OpenMP thread pools make them 10-100x slower (DESIGN.md §7).
# Parallelism comes from processes; a user who wants threads sets these before importing pwl.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

import envs as _envs  # noqa: E402,F401  (registers the gymnasium env)
