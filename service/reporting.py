"""One way to report a problem: stdlib `logging`, the first of each kind, the rest counted.

A link shared with strangers can deliver thousands of bad frames a second; logging each would
cost the loop its deadlines and drown the one line an operator needs. `Reports` logs the first
problem of each kind (with a note that further ones are counted) and counts every one; the
counts go into ``--stats`` and status.

`configure` sets up the command-line entry points' logging: one line per record on stderr,
``name: message`` (the logger names are ``guidance`` and ``plant_sim``), so a log reads the same
whichever process wrote it.
"""

from __future__ import annotations

import logging
import sys

ONCE_NOTE = "(reported once; further ones are counted)"
LOG_FORMAT = "%(name)s: %(message)s"


class Reports:
    """Counts problems per kind and logs the first of each kind.

    Parameters
    ----------
    logger : logging.Logger
        Where the first of each kind goes (at WARNING).
    """

    def __init__(self, logger: logging.Logger) -> None:
        self.counts: dict[str, int] = {}
        self.logger = logger

    def add(self, kind: str, detail: object) -> bool:
        """Count one problem of ``kind``; log it if it is the first. True if it was."""
        n = self.counts.get(kind, 0)
        self.counts[kind] = n + 1
        if n == 0:
            self.logger.warning("%s: %s %s", kind, detail, ONCE_NOTE)
        return n == 0

    def total(self) -> int:
        """Problems counted, all kinds."""
        return sum(self.counts.values())


class _Stderr(logging.StreamHandler):
    """A handler that writes to whatever `sys.stderr` is when a record comes.

    An entry point run in-process (a test's ``main([...])``, an embedding script) may outlive
    the stream that was stderr when it configured logging; a handler bound to that stream would
    then fail on every record of a thread still running.
    """

    @property
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, _value: object) -> None:
        pass  # StreamHandler.__init__ assigns one; the property always answers sys.stderr


def configure(level: int = logging.INFO) -> None:
    """Log ``name: message`` lines to stderr, flushed per record (a supervisor reads them live)."""
    root = logging.getLogger()
    if any(isinstance(h, _Stderr) for h in root.handlers):
        return
    handler = _Stderr()
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    root.addHandler(handler)
    root.setLevel(level)
