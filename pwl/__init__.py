"""pwl: planning with learning for an F1TENTH-scale car (paper: Zhou et al., BC + PPO path planning).

Importing `pwl` registers the gymnasium env `pwl/PathPlanning-v0`.
"""
__version__ = "0.1.0"

import envs as _envs  # noqa: E402,F401  (registers the gymnasium env)
