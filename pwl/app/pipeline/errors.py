"""User errors: the exception types that mean "bad input", and the one-line report of them.

Every command that reads user files (`pwl.run`, `pwl.render`, `pwl.analysis`, `pwl.plot`) catches
`error_types()` around its work and hands the error to `report`: one line on stderr and exit code 2;
`--debug` shows the traceback instead. Anything else is a bug and keeps its traceback.

The same concept as `pwl/core/errors.py` one level up: that module defines the bad-input base, this one
reports it.
"""
from __future__ import annotations

import sys
from typing import Callable

import pydantic

from pwl.core.cli import EXIT_USER_ERROR
from pwl.core.errors import UserError


def error_types(inputs: bool = True) -> tuple[type[BaseException], ...]:
    """The exception types of bad input: `UserError` (pwl/core/errors.py: every "your input is wrong"
    type derives from it) and pydantic's ValidationError; `inputs`: also OSError (an unreadable file)."""
    return (UserError, pydantic.ValidationError, OSError) if inputs else (UserError, pydantic.ValidationError)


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




def guarded(work: Callable[[], int], debug: bool, extra: tuple[type[BaseException], ...] = ()) -> int:
    """`work()`'s exit code; a bad-input error (`error_types()` and `extra`) as one line and exit 2, or
    raised with `debug` (a command's `--debug`)."""
    try:
        return work()
    except (*error_types(), *extra) as e:
        if debug:
            raise
        return report(e)
