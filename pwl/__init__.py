"""pwl: planning with learning for an F1TENTH-scale car (paper: Zhou et al., BC + PPO path planning).

The package is layered (docs/design.md):

- `pwl.core`: the foundation every other part imports (interfaces, registry, planning geometry,
  track and map I/O, results I/O); it imports nothing else of this repository.
- `envs`, `agents`, `controllers`, `pwl.raceline`: the simulator, the learners, the trackers and the
  raceline optimiser, built on `pwl.core` and independent of each other.
- `pwl.app`: the application (experiment config, runner, stages, evaluation, command-line tools).

`import pwl` is cheap (no gymnasium, torch or pymunk). The gymnasium id `pwl/PathPlanning-v0` is
registered by `import envs`; `import pwl` registers it too when gymnasium is already imported.
"""
import sys as _sys

from pwl.core import threads as _threads

_threads.limit_threads()

__version__ = "0.2.0"

if "gymnasium" in _sys.modules:  # `import gymnasium as gym; import pwl; gym.make("pwl/PathPlanning-v0")`
    import envs as _envs  # noqa: F401  (registers the id; light: the env module loads on make)
