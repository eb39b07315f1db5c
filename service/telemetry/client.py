"""Reading telemetry: the ``watch`` table, the ``record`` writer and the config query.

The zenoh side (:class:`Watcher`) only turns samples and liveliness changes into
:class:`Event` values on a queue; everything else (:class:`VesselTable`, :class:`TruthTrack`,
:class:`RecordWriter`) is plain logic on events, tested without a network.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import math
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import IO, Any, Self

import zenoh

from service.record.timeseries import COLUMNS
from service.telemetry import schema

__all__ = [
    "RECORD_COLUMNS",
    "RECORD_EXTRA_COLUMNS",
    "Event",
    "RecordWriter",
    "TruthTrack",
    "VesselTable",
    "VesselView",
    "Watcher",
    "query_config",
    "record",
    "watch",
]

RECORD_EXTRA_COLUMNS: tuple[str, ...] = (
    "seq", "t_node", "t_ref", "x_e", "y_e", "psi_e",
    "tau_cmd_surge", "tau_cmd_sway", "tau_cmd_yaw",
    "failsafe", "saturated", "overruns", "state_age", "lateness",
)  # fmt: skip
"""Telemetry fields a recording adds after the :data:`~service.record.timeseries.COLUMNS`."""

RECORD_COLUMNS = COLUMNS + RECORD_EXTRA_COLUMNS
"""The header of a recording."""

DEFAULT_HOLD = 0.5  # [s] wall time a row waits for the true disturbance at its time
DEFAULT_FLUSH_PERIOD = 0.25  # [s] rows reach the file at least this often
DEFAULT_REFRESH = 1.0  # [s] watch table refresh period
ONCE_TIMEOUT = 3.0  # [s] longest wait of ``watch --once``
ONCE_MIN_WAIT = 0.3  # [s] shortest: time for liveliness history to arrive
TRUTH_KEPT = 100_000  # [samples] disturbance samples kept for matching (about 17 min at 100 Hz)
_B_AXES = ("b_surge", "b_sway", "b_yaw")
_TAU_AXES = ("surge", "sway", "yaw")
_CLEAR = "\x1b[H\x1b[J"  # cursor home, clear to the end of the screen


@dataclass(frozen=True, slots=True)
class Event:
    """A telemetry sample or a liveliness change, as received.

    Attributes
    ----------
    sysid : int
        Vessel.
    channel : str
        One of :data:`service.telemetry.schema.CHANNELS`.
    alive : bool or None
        For a liveliness channel: the token appeared (True) or went (False); else None.
    data : dict or None
        The decoded JSON sample (None for liveliness).
    at : float
        Receive time, monotonic clock [s].
    """

    sysid: int
    channel: str
    alive: bool | None
    data: dict[str, Any] | None
    at: float


class Watcher:
    """Subscribes to the vessels' telemetry and liveliness and queues them as events.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    vessel : int, optional
        Only this vessel (default: all).

    Use as a context manager; :meth:`poll` returns what arrived.
    """

    def __init__(self, session: zenoh.Session, vessel: int | None = None) -> None:
        self.session = session
        self.vessel = vessel
        self.bad_samples = 0
        self._queue: queue.SimpleQueue[tuple[str, bytes | None, bool | None, float]] = (
            queue.SimpleQueue()
        )
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> Self:
        v: int | str = "*" if self.vessel is None else self.vessel
        put = self._queue.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes(), None, time.monotonic()))

        def on_alive(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            put((str(sample.key_expr), None, alive, time.monotonic()))

        try:
            self._stack.enter_context(
                self.session.liveliness().declare_subscriber(
                    schema.key(v, "*/alive"), on_alive, history=True
                )
            )
            self._stack.enter_context(
                self.session.declare_subscriber(schema.key(v, "**"), on_sample)
            )
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def poll(self, timeout: float) -> list[Event]:
        """The events that arrived, waiting up to ``timeout`` [s] for the first."""
        raw: list[tuple[str, bytes | None, bool | None, float]] = []
        try:
            raw.append(self._queue.get(timeout=max(timeout, 0.0)))
            while len(raw) < 10_000:
                raw.append(self._queue.get_nowait())
        except queue.Empty:
            pass
        events = []
        for key_expr, payload, alive, at in raw:
            parsed = schema.parse_key(key_expr)
            if parsed is None:
                continue
            sysid, channel = parsed
            data = None
            if payload is not None:
                try:
                    data = json.loads(payload)
                except ValueError:
                    self.bad_samples += 1
                    continue
                if not isinstance(data, dict):
                    self.bad_samples += 1
                    continue
            events.append(Event(sysid, channel, alive, data, at))
        return events


def query_config(session: zenoh.Session, sysid: int, timeout: float = 2.0) -> dict[str, Any] | None:
    """The ``guidance/config`` reply of vessel ``sysid`` (None if nobody answers in time)."""
    return _query(session, schema.key(sysid, schema.CONFIG), timeout)


def query_actuators(
    session: zenoh.Session, sysid: int, parameters: str = "", timeout: float = 5.0
) -> dict[str, Any] | None:
    """The ``guidance/actuators`` reply of vessel ``sysid`` to ``parameters`` (``lose=NAME``,
    ``restore=NAME`` or empty: `service.operator`); an error reply is a dict with ``error``.
    None if nobody answers in time."""
    selector = schema.key(sysid, schema.ACTUATORS) + (f"?{parameters}" if parameters else "")
    return _query(session, selector, timeout)


def _query(session: zenoh.Session, selector: str, timeout: float) -> dict[str, Any] | None:
    """The first JSON object replied to ``selector`` (an error reply's too).

    A session opened a moment ago may not have its links up yet, and a query sent then finds no
    queryable and ends at once: ask again until ``timeout`` [s].
    """
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return None
        for reply in session.get(selector, timeout=remaining):
            sample = reply.ok if reply.ok is not None else reply.err
            if sample is None:
                continue
            try:
                value = json.loads(sample.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(value, dict):
                return value
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))


# The watch table ---------------------------------------------------------------------------


@dataclass
class VesselView:
    """What is known of one vessel: who is alive and the latest samples."""

    sysid: int
    guidance_alive: bool = False
    sim_alive: bool = False
    telemetry: dict[str, Any] | None = None
    telemetry_at: float = math.nan  # receive time [s, monotonic]
    status: dict[str, Any] | None = None
    disturbance: dict[str, Any] | None = None
    samples: int = 0  # telemetry samples received
    lost: int = 0  # telemetry samples missing from the seq numbers

    @property
    def present(self) -> bool:
        """A liveliness token of the vessel is alive."""
        return self.guidance_alive or self.sim_alive

    @property
    def mode(self) -> str:
        """Mode from the status, else from the telemetry's failsafe flag, else ``?``."""
        if self.status and self.status.get("mode"):
            return str(self.status["mode"])
        if self.telemetry is not None:
            return "FAILSAFE" if self.telemetry.get("failsafe") else "TRACKING"
        return "?"


class VesselTable:
    """The watch table's state, driven by :class:`Event` values."""

    def __init__(self) -> None:
        self.views: dict[int, VesselView] = {}

    def apply(self, ev: Event) -> str | None:
        """Take one event; return a notice when a vessel's guidance or simulator comes or goes."""
        if ev.channel in (schema.GUIDANCE_ALIVE, schema.SIM_ALIVE):
            role = ev.channel.split("/")[0]
            attr = f"{role}_alive"
            view = self.views.get(ev.sysid)
            if ev.alive:
                if view is None:
                    view = self.views[ev.sysid] = VesselView(ev.sysid)
                if getattr(view, attr):
                    return None
                setattr(view, attr, True)
                return f"vessel {ev.sysid}: {role} up"
            if view is None or not getattr(view, attr):
                return None
            setattr(view, attr, False)
            if not view.present:
                del self.views[ev.sysid]
                return f"vessel {ev.sysid}: {role} gone (vessel gone)"
            return f"vessel {ev.sysid}: {role} gone"
        view = self.views.get(ev.sysid)
        if view is None:
            view = self.views[ev.sysid] = VesselView(ev.sysid)
        if ev.channel == schema.TELEMETRY and ev.data is not None:
            seq = ev.data.get("seq")
            prev = view.telemetry.get("seq") if view.telemetry else None
            if isinstance(seq, int) and isinstance(prev, int) and seq > prev + 1:
                view.lost += seq - prev - 1
            view.telemetry = ev.data
            view.telemetry_at = ev.at
            view.samples += 1
        elif ev.channel == schema.STATUS:
            view.status = ev.data
        elif ev.channel == schema.SIM_DISTURBANCE:
            view.disturbance = ev.data
        return None

    def present(self) -> list[VesselView]:
        """Vessels with a live token, by system id."""
        return [v for _, v in sorted(self.views.items()) if v.present]

    def render(self, now: float) -> list[str]:
        """The table as lines (``now`` on the monotonic clock, for sample ages)."""
        head = (
            f"{'vessel':>6} {'up':<8} {'mode':<19} {'t[s]':>9} {'x[m]':>9} {'y[m]':>9} "
            f"{'psi[rad]':>9} {'x_e[m]':>9} {'y_e[m]':>9} {'psi_e[rad]':>10} "
            f"{'bhat[N,N,Nm]':>26} {'b[N,N,Nm]':>26} {'age[s]':>7} {'lost':>5}"
        )
        lines = [head]
        for v in self.present():
            tel = v.telemetry or {}
            up = "+".join(r for r, a in (("guid", v.guidance_alive), ("sim", v.sim_alive)) if a)
            bhat = _triple(tel, ("bhat_surge", "bhat_sway", "bhat_yaw"))
            b = _triple(v.disturbance or {}, _B_AXES)
            age = now - v.telemetry_at if v.telemetry is not None else math.nan
            lines.append(
                f"{v.sysid:>6} {up:<8} {v.mode:<19} {_f(tel.get('t'), 9, 2)} "
                f"{_f(tel.get('x'), 9, 3)} {_f(tel.get('y'), 9, 3)} {_f(tel.get('psi'), 9, 4)} "
                f"{_f(tel.get('x_e'), 9, 4)} {_f(tel.get('y_e'), 9, 4)} "
                f"{_f(tel.get('psi_e'), 10, 5)} {bhat:>26} {b:>26} {_f(age, 7, 2)} {v.lost:>5}"
            )
        if len(lines) == 1:
            lines.append("(no vessels)")
        return lines


def _f(value: Any, width: int, decimals: int) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return f"{'-':>{width}}"
    return f"{value:>{width}.{decimals}f}"


def _triple(sample: Mapping[str, Any], names: Iterable[str]) -> str:
    return " ".join(_f(sample.get(n), 8, 2) for n in names)


def watch(
    watcher: Watcher,
    out: IO[str],
    *,
    duration: float | None = None,
    once: bool = False,
    refresh: float = DEFAULT_REFRESH,
    tty: bool | None = None,
    stop: threading.Event | None = None,
) -> VesselTable:
    """Run the watch table until ``duration`` [s] passes, ``stop`` is set, or (``once``) the
    table is complete; return its final state.

    On a terminal (``tty``) the table is redrawn in place every ``refresh`` [s]; otherwise
    each notice and each table is written as plain lines.
    """
    tty = out.isatty() if tty is None else tty
    table = VesselTable()
    start = time.monotonic()
    if once:
        duration = ONCE_TIMEOUT if duration is None else duration
    deadline = math.inf if duration is None else start + duration
    next_draw = start if not once else math.inf
    notices: deque[str] = deque(maxlen=5)

    def draw(now: float) -> None:
        lines = table.render(now)
        if tty:
            out.write(_CLEAR + "\n".join([*lines, "", *notices]) + "\n")
        else:
            out.write("\n".join(lines) + "\n")
        out.flush()

    while True:
        now = time.monotonic()
        if (stop is not None and stop.is_set()) or now >= deadline:
            break
        for ev in watcher.poll(min(0.1, max(deadline - now, 0.0))):
            notice = table.apply(ev)
            if notice:
                notices.append(notice)
                if not tty and not once:
                    out.write(notice + "\n")
                    out.flush()
        now = time.monotonic()
        if once:
            views = table.present()
            complete = bool(views) and all(v.telemetry is not None for v in views)
            if now - start >= ONCE_MIN_WAIT and complete:
                break
        elif now >= next_draw:
            draw(now)
            next_draw = now + refresh
    draw(time.monotonic())
    return table


# Recording ---------------------------------------------------------------------------------


class TruthTrack:
    """The simulator's true disturbance samples, looked up by time (linear interpolation).

    Parameters
    ----------
    kept : int
        Samples kept; older ones are forgotten.
    """

    def __init__(self, kept: int = TRUTH_KEPT) -> None:
        self.kept = kept
        self._t: list[float] = []
        self._b: list[tuple[float, float, float]] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def latest(self) -> float:
        """Time of the newest sample [s] (-inf when empty)."""
        return self._t[-1] if self._t else -math.inf

    def add(self, sample: Mapping[str, Any]) -> None:
        """Add a ``sim/disturbance`` sample (ignored if malformed or out of order)."""
        try:
            t = float(sample["t"])
            b = (float(sample["b_surge"]), float(sample["b_sway"]), float(sample["b_yaw"]))
        except (KeyError, TypeError, ValueError):
            return
        if self._t and t <= self._t[-1]:
            return
        self._t.append(t)
        self._b.append(b)
        if len(self._t) > 2 * self.kept:
            del self._t[: -self.kept]
            del self._b[: -self.kept]

    def at(self, t: float) -> tuple[float, float, float] | None:
        """``b`` at time ``t`` [s]: exact, interpolated, or None outside the samples' span."""
        if not self._t or not self._t[0] <= t <= self._t[-1]:
            return None
        i = bisect.bisect_left(self._t, t)
        if self._t[i] == t:
            return self._b[i]
        t0, t1 = self._t[i - 1], self._t[i]
        w = (t - t0) / (t1 - t0)
        b0, b1 = self._b[i - 1], self._b[i]
        return (
            b0[0] + w * (b1[0] - b0[0]),
            b0[1] + w * (b1[1] - b0[1]),
            b0[2] + w * (b1[2] - b0[2]),
        )


def _num(value: Any) -> float:
    if isinstance(value, bool):
        return 1.0 if value else 0.0
    if isinstance(value, (int, float)):
        return float(value)
    return math.nan


class RecordWriter:
    """Turns telemetry and disturbance samples into rows of :data:`RECORD_COLUMNS`.

    Each row waits up to ``hold`` [s] (wall) for a true-disturbance sample at or after its
    time; then ``b_*`` is interpolated, or NaN when no simulator publishes one. ``tau_*`` is the
    applied force where the telemetry knows it, else the commanded one (what a zero-order-hold
    vehicle applies). Rows are written as whole lines, in one ``write`` per :meth:`flush`.

    Parameters
    ----------
    out : binary file
        Where to write (the header is written at once).
    hold : float
        Longest wait of a row for its disturbance sample [s].
    """

    columns: tuple[str, ...] = RECORD_COLUMNS

    def __init__(self, out: IO[bytes], hold: float = DEFAULT_HOLD) -> None:
        self.out = out
        self.hold = hold
        self.rows = 0  # rows written
        self.truth = TruthTrack()
        self.truth_expected = False  # a simulator is alive or has published
        self._pending: deque[tuple[float, dict[str, Any]]] = deque()
        self._lines: list[str] = []
        self.out.write((",".join(self.columns) + "\n").encode())
        self.out.flush()

    def add_telemetry(self, sample: Mapping[str, Any], now: float) -> None:
        """Queue a ``guidance/telemetry`` sample received at ``now`` [s, monotonic]."""
        self._pending.append((now, dict(sample)))

    def add_disturbance(self, sample: Mapping[str, Any]) -> None:
        """Take a ``sim/disturbance`` sample."""
        self.truth_expected = True
        self.truth.add(sample)

    def row(self, sample: Mapping[str, Any]) -> list[float]:
        """The values of one row, in :attr:`columns` order."""
        t = _num(sample.get("t"))
        b = self.truth.at(t) if math.isfinite(t) else None
        values: dict[str, float] = {name: _num(sample.get(name)) for name in self.columns}
        for axis in _TAU_AXES:
            if not math.isfinite(values[f"tau_{axis}"]):
                values[f"tau_{axis}"] = _num(sample.get(f"tau_cmd_{axis}"))
        for i, name in enumerate(_B_AXES):
            values[name] = b[i] if b is not None else math.nan
        return [values[name] for name in self.columns]

    def process(self, now: float, final: bool = False) -> int:
        """Turn the pending samples that are ready (all, if ``final``) into lines."""
        done = 0
        while self._pending:
            arrived, sample = self._pending[0]
            t = _num(sample.get("t"))
            ready = (
                final
                or not self.truth_expected
                or self.truth.latest >= t
                or now - arrived >= self.hold
            )
            if not ready:
                break
            self._pending.popleft()
            self._lines.append(",".join(f"{v:.12g}" for v in self.row(sample)) + "\n")
            done += 1
        return done

    def flush(self, now: float, final: bool = False) -> None:
        """Process what is ready and write it out."""
        self.process(now, final)
        if self._lines:
            self.out.write("".join(self._lines).encode())
            self.rows += len(self._lines)
            self._lines.clear()
        self.out.flush()


def record(
    watcher: Watcher,
    writer: RecordWriter,
    *,
    vessel: int | None = None,
    duration: float | None = None,
    stop: threading.Event | None = None,
    flush_period: float = DEFAULT_FLUSH_PERIOD,
    note: Callable[[str], None] | None = None,
) -> int:
    """Record one vessel's telemetry into ``writer`` until ``duration`` [s] or ``stop``.

    With ``vessel`` None the first vessel whose telemetry arrives is recorded. Returns the rows
    written; the file is complete (every row flushed) when this returns.
    """
    note = note or (lambda msg: print(msg, file=sys.stderr, flush=True))
    start = time.monotonic()
    deadline = math.inf if duration is None else start + duration
    next_flush = start + flush_period
    recording = _Recording(writer=writer, note=note, chosen=vessel)
    try:
        while True:
            now = time.monotonic()
            if (stop is not None and stop.is_set()) or now >= deadline:
                break
            for ev in watcher.poll(min(0.05, max(deadline - now, 0.0))):
                recording.take(ev)
            now = time.monotonic()
            if now >= next_flush:
                writer.flush(now)
                next_flush = now + flush_period
    finally:
        # Samples still in flight: take what has already arrived, then write everything.
        recording.take_last(watcher.poll(0.0))
        writer.flush(time.monotonic(), final=True)
    return writer.rows


@dataclass
class _Recording:
    """Which vessel :func:`record` follows, and the events it passes to the writer.

    Until the first telemetry sample chooses the vessel (unless ``chosen`` is given), the
    simulators alive and their disturbance samples are kept per vessel, so that the chosen
    one's truth is not lost to the wait.
    """

    writer: RecordWriter
    note: Callable[[str], None]
    chosen: int | None  # the vessel recorded (None: the first whose telemetry arrives)
    ignored: set[int] = field(default_factory=set)  # vessels whose telemetry was left out
    early: dict[int, deque[dict[str, Any]]] = field(default_factory=dict)  # disturbance samples
    sims: set[int] = field(default_factory=set)  # vessels whose simulator is alive

    def take(self, ev: Event) -> None:
        """One event while recording."""
        if self.chosen is None and not self._choose(ev):
            return
        if ev.sysid != self.chosen:
            if ev.channel == schema.TELEMETRY and ev.sysid not in self.ignored:
                self.ignored.add(ev.sysid)
                self.note(
                    f"vessel {ev.sysid} ignored (recording vessel {self.chosen}; see --vessel)"
                )
            return
        if ev.channel == schema.TELEMETRY and ev.data is not None:
            self.writer.add_telemetry(ev.data, ev.at)
        elif ev.channel == schema.SIM_DISTURBANCE and ev.data is not None:
            self.writer.add_disturbance(ev.data)
        elif ev.channel == schema.SIM_ALIVE and ev.alive:
            self.writer.truth_expected = True

    def _choose(self, ev: Event) -> bool:
        """Before the choice: keep what a simulator says; the first telemetry sample chooses
        its vessel (True: ``ev`` did, and is to be recorded)."""
        if ev.channel == schema.SIM_DISTURBANCE and ev.data is not None:
            self.early.setdefault(ev.sysid, deque(maxlen=1000)).append(ev.data)
        elif ev.channel == schema.SIM_ALIVE:
            (self.sims.add if ev.alive else self.sims.discard)(ev.sysid)
        if ev.channel != schema.TELEMETRY:
            return False
        self.chosen = ev.sysid
        self.note(f"recording vessel {self.chosen}")
        self.writer.truth_expected = self.writer.truth_expected or self.chosen in self.sims
        for sample in self.early.pop(self.chosen, ()):
            self.writer.add_disturbance(sample)
        return True

    def take_last(self, events: Iterable[Event]) -> None:
        """The chosen vessel's samples that arrived as the recording stopped."""
        for ev in events:
            if ev.sysid == self.chosen and ev.data is not None:
                if ev.channel == schema.TELEMETRY:
                    self.writer.add_telemetry(ev.data, ev.at)
                elif ev.channel == schema.SIM_DISTURBANCE:
                    self.writer.add_disturbance(ev.data)
