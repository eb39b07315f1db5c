"""Command-line plumbing shared by the project's entry points.

Bad input (a config file, a field, an option) ends a command with one line on stderr naming
what is wrong and exit status 2, never a traceback.

The ``type=`` helpers (`integer`, `number`, `seconds`, `checked`) raise
`argparse.ArgumentTypeError` with ``expected WHAT, got 'TEXT'``; argparse prefixes the flag, so
the line names both the flag and the value typed.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from protocol.signing import SigningKeyError, load_key
from service.core.errors import ParameterError

T = TypeVar("T")
ArgumentContainer = argparse.ArgumentParser | argparse._ArgumentGroup  # where add_argument goes

EXIT_USAGE = 2


class UsageError(Exception):
    """A command-line value is wrong (the message names it)."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse`` that reports errors in one line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def checked(parse: Callable[[str], T]) -> Callable[[str], T]:
    """``parse`` as an argparse ``type=``: its ValueError message becomes the one-line error
    (argparse would otherwise print only "invalid value")."""

    def wrapped(text: str) -> T:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return wrapped


def integer(low: int, high: int | None = None, *, what: str | None = None) -> Callable[[str], int]:
    """A ``type=`` for an integer in ``[low, high]`` (no upper bound if ``high`` is None).

    ``what`` describes the accepted values in the error (default "an integer in [LOW, HIGH]"
    or "an integer >= LOW").
    """
    if what is None:
        what = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


def number(
    *,
    low: float = 0.0,
    high: float | None = None,
    strict: bool = False,
    finite: bool = True,
    what: str | None = None,
) -> Callable[[str], float]:
    """A ``type=`` for a real number ``>= low`` (``> low`` if ``strict``), ``<= high`` if given.

    NaN is always refused, infinity unless ``finite`` is False. ``what`` describes the accepted
    values in the error (default "a finite number >= LOW", "> LOW" or "in [LOW, HIGH]").
    """
    if what is None:
        if high is not None:
            what = f"a number in [{low:g}, {high:g}]"
        else:
            what = f"a finite number {'>' if strict else '>='} {low:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        ok = value > low if strict else value >= low  # False for NaN
        ok = ok and (high is None or value <= high) and (math.isfinite(value) or not finite)
        if not ok:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


probability = number(high=1.0, what="a probability in [0, 1]")
"""A ``type=`` for a probability in [0, 1]."""

seconds = number(strict=True, what="a positive time in seconds")
"""A ``type=`` for a finite time > 0 [s]."""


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


def exit_process(code: int) -> NoReturn:
    """End the process with ``code`` (an entry point's last call).

    A daemon thread still inside native code at exit (a zenoh call that had not returned when
    its publisher gave up waiting for it) aborts the interpreter's finalization ("FATAL:
    exception not rethrown", status -6) when the call returns into a finalizing interpreter.
    Then the process ends without finalizing, once what it wrote is flushed: every output is
    written before ``main`` returns."""
    if any(t.daemon and t.is_alive() for t in threading.enumerate()):
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)
    sys.exit(code)


READY = b"ready\n"  # --ready-fd: listening
DONE = b"done\n"  # --done-fd: the run has ended (outputs written)


def add_ready_fd(parser: argparse.ArgumentParser) -> None:
    """Add ``--ready-fd FD`` (see `ready_signal`) to ``parser``."""
    _add_fd(parser, "--ready-fd", "'ready' to this inherited file descriptor once listening")


def add_done_fd(parser: argparse.ArgumentParser) -> None:
    """Add ``--done-fd FD`` (see `done_signal`) to ``parser``."""
    _add_fd(parser, "--done-fd", "'done' to this inherited file descriptor when the run has "
            "ended and its outputs are written")  # fmt: skip


def add_events_fd(parser: argparse.ArgumentParser) -> None:
    """Add ``--events-fd FD`` (see `service.reporting.EventChannel`) to ``parser``."""
    _add_fd(parser, "--events-fd", "milestones (armed, failsafe, restart, ...) as JSON lines to "
            "this inherited file descriptor")  # fmt: skip


SIGNING_KEY_HELP = (
    "MAVLink 2 signing key file (64 hex digits, mode 0600; make one with "
    "python -m protocol.signing keygen FILE)"
)


def command_parser(prog: str, description: str) -> tuple[ArgumentParser, Any]:
    """A parser of ``prog COMMAND ...`` and its subparsers (``add_parser`` each command; the
    chosen one is ``args.command``)."""
    parser = ArgumentParser(prog=prog, description=description)
    return parser, parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)


def add_signing_key(parser: argparse.ArgumentParser | ArgumentContainer, use: str) -> None:
    """Add ``--signing-key FILE`` to ``parser``; ``use`` says what is signed with it."""
    parser.add_argument("--signing-key", type=Path, metavar="FILE",
                        help=f"{SIGNING_KEY_HELP}: {use}")  # fmt: skip


def read_signing_key(path: Path | None) -> bytes | None:
    """The key in ``--signing-key``'s file; a bad file is a `UsageError` naming the option."""
    try:
        return None if path is None else load_key(path)
    except SigningKeyError as exc:
        raise UsageError(f"--signing-key: {exc}") from None


def add_telemetry_options(parser: argparse.ArgumentParser | ArgumentContainer, what: str) -> None:
    """Add ``--no-telemetry`` and ``--telemetry-decimation N``; ``what`` is what is published."""
    parser.add_argument(
        "--no-telemetry", action="store_true", help=f"do not publish {what} on zenoh"
    )
    parser.add_argument(
        "--telemetry-decimation",
        type=integer(1, 10**6),
        default=1,
        metavar="N",
        help=f"publish every N-th tick's {what} (default 1: every tick)",
    )


def fd_problem(fd: int) -> str | None:
    """Why ``fd`` is not an open file descriptor of this process (None: it is)."""
    try:
        os.fstat(fd)
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def inherited_fd(text: str) -> int:
    """A ``type=`` for an open, inherited file descriptor (a supervisor's pipe)."""
    fd = integer(0, 2**16)(text)
    problem = fd_problem(fd)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"{fd}: not an open descriptor ({problem})")
    return fd


def _add_fd(parser: argparse.ArgumentParser, flag: str, what: str) -> None:
    parser.add_argument(
        flag,
        type=inherited_fd,
        metavar="FD",
        help=f"write {what}, then close it (a supervisor's channel, instead of reading logs)",
    )


def ready_signal(fd: int) -> Callable[[], None]:
    """A call that writes ``ready`` to the inherited file descriptor ``fd`` and closes it: how a
    child process tells its supervisor (``plant_sim sitl``, a test) that it is listening,
    without anyone parsing its log."""
    return _fd_signal(fd, READY)


def done_signal(fd: int) -> Callable[[], None]:
    """A call that writes ``done`` to the inherited file descriptor ``fd`` and closes it: the
    run has ended (the supervisor may stop the other processes at once)."""
    return _fd_signal(fd, DONE)


def _fd_signal(fd: int, word: bytes) -> Callable[[], None]:
    def send() -> None:  # not "signal": that is the module stop_on_signals uses
        try:
            os.write(fd, word)
        finally:
            os.close(fd)

    return send


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event | None = None) -> Iterator[threading.Event]:
    """An event (``stop``, or a new one) set by SIGINT and SIGTERM while the block runs; the
    previous handlers are restored after. Off the main thread (where Python cannot take
    signals) the event is only yielded."""
    event = stop if stop is not None else threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return

    def handler(signum: int, frame: object) -> None:
        event.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield event
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
