"""User errors: the exception types that mean "bad input", and the one-line report of them.

Every command that reads user files (`pwl.run`, `pwl.render`, `pwl.analysis`, `pwl.plot`) catches
`error_types()` around its work and hands the error to `report`: one line on stderr and exit code 2;
`--debug` shows the traceback instead. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import sys

import pydantic

from envs.config import EnvConfigError
from pwl.app.config import ConfigError
from pwl.core.cli import EXIT_USER_ERROR
from pwl.core.registry import RegistryError
from pwl.core.results import FolderLockedError
from pwl.core.track import TrackError


def error_types(inputs: bool = True) -> tuple[type[BaseException], ...]:
    """The exception types of bad input (`inputs`: also OSError, e.g. an unreadable file)."""
    types: list[type[BaseException]] = [ConfigError, TrackError, RegistryError, pydantic.ValidationError,
                                        FolderLockedError, EnvConfigError]
    policy = sys.modules.get("agents.policy")  # not imported: no checkpoint was read (keeps torch out)
    if policy is not None:
        types.append(policy.CheckpointError)
    if inputs:
        types.append(OSError)
    return tuple(types)


def describe(e: BaseException) -> str:
    """One line for a user error: what kind, which file or key, what is wrong."""
    if isinstance(e, pydantic.ValidationError):
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        text = f"{e.title}: {loc + ': ' if loc else ''}{err['msg'].removeprefix('Value error, ')}"
    elif isinstance(e, OSError) and e.strerror:
        where = f"{e.filename}: " if e.filename is not None else ""
        text = f"{where}{e.strerror}"
    else:
        text = str(e) or e.__class__.__name__
    label = {"ConfigError": "config error", "EnvConfigError": "config error", "TrackError": "track error",
             "CheckpointError": "checkpoint error"}.get(type(e).__name__, "error")
    line = " ".join(text.split())  # one line, whatever the message held
    return f"{label}: {line[:2000]}"


def report(e: BaseException) -> int:
    print(describe(e), file=sys.stderr)
    return EXIT_USER_ERROR


