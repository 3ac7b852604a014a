"""The commands' argument parser: a usage error is one line on stderr and exit code 2."""
from __future__ import annotations

import argparse
import sys

EXIT_USER_ERROR = 2  # every bad input, whichever command read it


class Parser(argparse.ArgumentParser):
    """argparse's parser whose usage errors are one line on stderr and exit 2, like every other bad
    input (argparse prints the whole usage block first); `--help` still shows the usage. Sub-command
    parsers are of the same class (argparse makes them with `type(parser)`)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USER_ERROR)
