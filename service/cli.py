"""Command-line plumbing shared by the project's entry points.

Bad input (a config file, a field, an option) ends a command with one line on stderr naming
what is wrong and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from service.timeseries import TimeseriesError
from service.validation import ConfigError

EXIT_USAGE = 2


class UsageError(Exception):
    """A command-line value is wrong (the message names it)."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` that reports errors in one line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def run(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Call ``main`` and turn expected errors into one line and exit status 2."""
    try:
        return main(argv)
    except (ConfigError, UsageError, TimeseriesError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
