"""Minimum-curvature raceline optimiser (paper eq. 2-3); `python -m pwl.raceline` is its CLI."""
from pwl.raceline.optimizer import *  # noqa: F401,F403
from pwl.raceline.optimizer import load_or_optimize, main, optimize_raceline  # noqa: F401
