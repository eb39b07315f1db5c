"""``python -m service.telemetry``: watch, record and plot the vessels' zenoh telemetry.

::

    python -m service.telemetry watch  [--vessel N] [--once | --duration S] [session options]
    python -m service.telemetry record --out FILE.csv [--vessel N] [--duration S] [session options]
    python -m service.telemetry plot   FILE.csv --out DIR
    python -m service.telemetry config [--vessel N] [session options]

Session options: ``--zenoh-config FILE`` (else ``$ZENOH_CONFIG``), ``--connect ENDPOINT``,
``--listen ENDPOINT``, ``--mode peer|client``; from another host, ``--connect tcp/HOST:PORT``.
Bad options and files end with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path

import zenoh

from service.config.arguments import (
    ArgumentParser,
    UsageError,
    command_parser,
    integer,
    run,
    seconds,
    stop_on_signals,
)
from service.record.figures import matplotlib_missing, write_figures
from service.record.timeseries import Timeseries
from service.telemetry.client import (
    RecordWriter,
    Watcher,
    query_actuators,
    query_config,
    record,
    watch,
)
from service.telemetry.session import (
    SessionSettings,
    TelemetryError,
    add_session_arguments,
    open_session,
    peer_count,
    zenoh_message,
)

NO_PEER_NOTE_AFTER = 2.0  # [s] before "no zenoh peer" is noted on stderr


_vessel = integer(0, 255, what="a system id in [0, 255]")  # a --vessel (MAVLink)


def _parser() -> ArgumentParser:
    p, sub = command_parser(
        "python -m service.telemetry", "Watch, record and plot the vessels' zenoh telemetry."
    )

    w = sub.add_parser("watch", help="live table of the vessels found through liveliness")
    w.add_argument("--vessel", type=_vessel, metavar="N", help="only this system id")
    w.add_argument(
        "--once",
        action="store_true",
        help="print the table once, when every vessel found has reported, and exit",
    )
    w.add_argument(
        "--duration",
        type=seconds,
        metavar="S",
        help="stop after S seconds (with --once: the longest wait, default 3)",
    )
    w.add_argument("--refresh", type=seconds, default=1.0, metavar="S", help="table period")
    add_session_arguments(w)

    r = sub.add_parser("record", help="write one vessel's telemetry as timeseries.csv columns")
    r.add_argument("--out", type=Path, required=True, metavar="FILE.csv", help="output file")
    r.add_argument("--vessel", type=_vessel, metavar="N", help="system id (default: the first)")
    r.add_argument("--duration", type=seconds, metavar="S", help="stop after S seconds")
    r.add_argument(
        "--hold",
        type=seconds,
        default=0.5,
        metavar="S",
        help="longest wait of a row for the simulator's disturbance sample (default 0.5)",
    )
    add_session_arguments(r)

    f = sub.add_parser("plot", help="the paper's Figures 1-4 from a recording")
    f.add_argument("recording", type=Path, metavar="FILE.csv")
    f.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    f.add_argument("--title", default=None, help="figure title suffix (default: the file name)")

    c = sub.add_parser("config", help="print a vessel's active configuration and version")
    c.add_argument("--vessel", type=_vessel, default=1, metavar="N", help="system id (default 1)")
    c.add_argument("--timeout", type=seconds, default=2.0, metavar="S", help="reply timeout")
    add_session_arguments(c)

    a = sub.add_parser(
        "actuators",
        help="a vessel's actuators and those lost; or report one lost (or back) to its guidance",
    )
    a.add_argument("--vessel", type=_vessel, default=1, metavar="N", help="system id (default 1)")
    which = a.add_mutually_exclusive_group()
    which.add_argument("--lose", metavar="NAME", help="the actuator is lost: allocate without it")
    which.add_argument("--restore", metavar="NAME", help="the actuator works again")
    a.add_argument("--timeout", type=seconds, default=5.0, metavar="S", help="reply timeout")
    add_session_arguments(a)
    return p


@contextmanager
def _session(settings: SessionSettings) -> Iterator[zenoh.Session]:
    """An open session, with a one-time note when its connect endpoints do not answer."""
    with open_session(settings) as session:
        timer = None
        if settings.connect:

            def check() -> None:
                try:
                    if peer_count(session) == 0:
                        eps = ", ".join(settings.connect)
                        print(f"note: no zenoh peer reachable at {eps} yet", file=sys.stderr)
                except zenoh.ZError:
                    pass

            timer = threading.Timer(NO_PEER_NOTE_AFTER, check)
            timer.daemon = True
            timer.start()
        try:
            yield session
        except zenoh.ZError as exc:
            raise TelemetryError(f"zenoh: {zenoh_message(exc)}") from None
        finally:
            if timer is not None:
                timer.cancel()


def main_watch(args: argparse.Namespace) -> int:
    """``watch``."""
    settings = SessionSettings.from_args(args)
    with (
        _session(settings) as session,
        Watcher(session, args.vessel) as watcher,
        suppress(KeyboardInterrupt),
    ):
        watch(
            watcher,
            sys.stdout,
            duration=args.duration,
            once=args.once,
            refresh=args.refresh,
        )
    return 0


def main_record(args: argparse.Namespace) -> int:
    """``record``."""
    out: Path = args.out
    if out.is_dir():
        raise UsageError(f"--out {out}: is a directory, expected a CSV file name")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: directory {out.parent} does not exist")
    settings = SessionSettings.from_args(args)
    with _session(settings) as session, Watcher(session, args.vessel) as watcher:
        try:
            fh = out.open("wb")
        except OSError as exc:
            raise UsageError(f"--out {out}: cannot write: {exc.strerror}") from None
        with fh, stop_on_signals() as stop:
            writer = RecordWriter(fh, hold=args.hold)
            rows = record(watcher, writer, vessel=args.vessel, duration=args.duration, stop=stop)
    print(f"wrote {rows} rows to {out}")
    return 0


def main_plot(args: argparse.Namespace) -> int:
    """``plot``."""
    missing = matplotlib_missing()
    if missing:
        raise UsageError(missing)
    ts = Timeseries.read_csv(args.recording)
    if len(ts) == 0:
        raise UsageError(f"{args.recording}: no rows to plot")
    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: not a directory")
    out.mkdir(parents=True, exist_ok=True)
    title = args.title if args.title is not None else args.recording.name
    for path in write_figures(ts, out, title):
        print(path)
    return 0


def main_config(args: argparse.Namespace) -> int:
    """``config``."""
    with _session(SessionSettings.from_args(args)) as session:
        reply = query_config(session, args.vessel, args.timeout)
    if reply is None:
        print(
            f"error: vessel {args.vessel}: no config reply within {args.timeout:g} s",
            file=sys.stderr,
        )
        return 1
    print(json.dumps(reply, indent=2))
    return 0


def main_actuators(args: argparse.Namespace) -> int:
    """``actuators``: one line (the change and the axes given up), or the state as JSON."""
    parameters = (
        f"lose={args.lose}" if args.lose else f"restore={args.restore}" if args.restore else ""
    )
    with _session(SessionSettings.from_args(args)) as session:
        reply = query_actuators(session, args.vessel, parameters, args.timeout)
    if reply is None:
        print(f"error: vessel {args.vessel}: no actuators reply within {args.timeout:g} s",
              file=sys.stderr)  # fmt: skip
        return 1
    if "error" in reply:
        print(f"error: vessel {args.vessel}: {reply['error']}", file=sys.stderr)
        return 1
    print(reply["text"] if "text" in reply else json.dumps(reply))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (``python -m service.telemetry``): one line and exit status 2 for bad
    input."""
    return run(_main, argv)


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(argv)
    commands = {
        "watch": main_watch,
        "record": main_record,
        "plot": main_plot,
        "config": main_config,
        "actuators": main_actuators,
    }
    return commands[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
