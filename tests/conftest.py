"""Shared fixtures: paths to the shipped tracks and small synthetic maps written to tmp dirs."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SKIR = ROOT / "assets" / "tracks" / "skir"


@pytest.fixture
def skir():
    return SKIR


@pytest.fixture
def fresh_log_handler():
    """The commands bind the `pwl` log handler to the sys.stdout of their first call, and pytest swaps
    sys.stdout per test: each test gets a handler of its own, and the warnings given once per process
    anew (modules that run commands use this
    with `pytestmark = pytest.mark.usefixtures("fresh_log_handler")`)."""
    import logging

    from pwl.core import track

    logger = logging.getLogger("pwl")
    saved = logger.handlers[:]
    logger.handlers.clear()
    track._warned.clear()  # `warn_once`: each test sees its own warnings
    yield
    logger.handlers[:] = saved


@pytest.fixture(scope="module")
def env_spec():
    """The default env's obs spec (policies and checkpoints made to match it, or not)."""
    from envs.path_env import PathPlanningEnv

    env = PathPlanningEnv({"env": {"time_limit_s": 0.5}})
    spec = env.obs_spec
    env.close()
    return spec
