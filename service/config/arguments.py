"""Command-line plumbing shared by the project's entry points.

Bad input (a config file, a field, an option) ends a command with one line on stderr naming
what is wrong and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from service.core.errors import ParameterError

EXIT_USAGE = 2


class UsageError(Exception):
    """A command-line value is wrong (the message names it)."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` that reports errors in one line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def output_dir(path: Path, option: str) -> Path:
    """Create the output directory ``path`` (and its parents) before a run, or raise
    `UsageError` naming ``option``, rather than fail with a traceback after the run."""
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {path}: not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot create: {exc.strerror}") from None
    return path


def output_file(path: Path, option: str) -> Path:
    """Check before a run that the file ``path``, written when it stops, can be: its directory
    exists and it is not one; else raise `UsageError` naming ``option``."""
    if path.is_dir():
        raise UsageError(f"{option} {path}: is a directory, expected a file name")
    if not path.parent.is_dir():
        raise UsageError(f"{option} {path}: directory {path.parent} does not exist")
    return path


def run(main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Call ``main`` and turn expected errors into one line and exit status 2."""
    try:
        return main(argv)
    except (ParameterError, UsageError) as exc:  # ConfigError, TimeseriesError among them
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
