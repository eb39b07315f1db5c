"""One way to report a problem: stdlib `logging`, the first of each kind, the rest counted.

A link shared with strangers can deliver thousands of bad frames a second; logging each would
cost the loop its deadlines and drown the one line an operator needs. `Reports` logs the first
problem of each kind (with a note that further ones are counted) and counts every one; the
counts go into ``--stats`` and status.

`configure` sets up the command-line entry points' logging: one line per record on stderr,
``name: message`` (the logger names are ``guidance`` and ``plant_sim``), so a log reads the same
whichever process wrote it.

Milestones (the vehicle armed, a failsafe, a restart followed) are log records that carry a
machine-readable name (``extra=milestone("failsafe")``). `EventChannel` writes them, one JSON
line each, to a supervisor's pipe (``--events-fd``): a program learns what happened from names,
never by matching the log's words, which are for people and may change.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
from collections.abc import Iterator

ONCE_NOTE = "(reported once; further ones are counted)"
LOG_FORMAT = "%(name)s: %(message)s"
EVENT = "event"  # the LogRecord attribute that names a milestone
EVENT_DETAIL = "event_detail"  # ... and the one that holds its fields
# [chars] of a milestone's log text on its JSON line: escaped to ASCII (at most 6 bytes a
# character) the line stays within PIPE_BUF (4096 bytes), so a write is whole or not at all.
EVENT_TEXT_LIMIT = 512


class Reports:
    """Counts problems per kind and logs the first of each kind (milestone ``problem``, with
    the ``kind``).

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
        if n == 0:  # a milestone too: a supervisor learns of each new kind of problem
            extra = milestone("problem", kind=kind)
            self.logger.warning("%s: %s %s", kind, detail, ONCE_NOTE, extra=extra)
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


def milestone(name: str, **detail: bool | int | float | str) -> dict[str, object]:
    """The ``extra=`` of a log call that marks milestone ``name``, with ``detail`` fields for
    its JSON line (see `EventChannel`)."""
    return {EVENT: name, EVENT_DETAIL: detail}


class EventChannel(logging.Handler):
    """Milestones as JSON lines on an inherited file descriptor (``--events-fd``).

    Each line is ``{"event": name, ...its detail fields, "logger": ..., "text": the log
    message, "time": UNIX [s]}``; records without a milestone name are ignored. Writes never
    block the loop: a line the pipe cannot take (a reader that stopped reading, or is gone) is
    counted in `lost`.

    Parameters
    ----------
    fd : int
        An open, writable descriptor (a pipe); it is made non-blocking, and closed by `close`.
    """

    def __init__(self, fd: int) -> None:
        super().__init__(logging.INFO)
        os.set_blocking(fd, False)
        self.fd = fd
        self.lost = 0

    def emit(self, record: logging.LogRecord) -> None:
        name = getattr(record, EVENT, None)
        if name is None or self.fd < 0:
            return
        line = {"event": name, **getattr(record, EVENT_DETAIL, {}), "logger": record.name,
                "text": record.getMessage()[:EVENT_TEXT_LIMIT], "time": record.created}  # fmt: skip
        data = (json.dumps(line) + "\n").encode()
        try:
            if os.write(self.fd, data) != len(data):  # a pipe writes a short line whole
                self.lost += 1
        except OSError:  # full (BlockingIOError) or no reader (BrokenPipeError)
            self.lost += 1

    def close(self) -> None:
        if self.fd >= 0:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = -1
        super().close()


@contextlib.contextmanager
def events_to(fd: int | None) -> Iterator[EventChannel | None]:
    """This process's milestones on ``fd`` while the block runs (the entry points'
    ``--events-fd``; None: nowhere): an `EventChannel` on the root logger, whose level is
    lowered to INFO if it was higher (milestones are INFO records). The channel is removed and
    ``fd`` closed after."""
    if fd is None:
        yield None
        return
    channel = EventChannel(fd)
    try:
        with handler_on(logging.getLogger(), channel, logging.INFO):
            yield channel
    finally:
        channel.close()


@contextlib.contextmanager
def handler_on(logger: logging.Logger, handler: logging.Handler, level: int) -> Iterator[None]:
    """``handler`` on ``logger`` while the block runs, the logger's level lowered to ``level``
    if it was higher; both put back after."""
    before = logger.level
    logger.addHandler(handler)
    if logger.getEffectiveLevel() > level:
        logger.setLevel(level)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(before)
