"""Publishing the guidance service's telemetry on zenoh, off the control path.

The control thread only calls :meth:`TelemetryPublisher.publish_tick` and
:meth:`TelemetryPublisher.publish_status` (the simulator's ``plant_sim.truth`` publisher, built
on the same `BackgroundPublisher`, calls its own ``publish_state``). Each is a few hundred
nanoseconds: a decimation counter, a sequence number and an append to a bounded, lock-free queue.
Nothing there touches zenoh, JSON or the network, and nothing there raises for a network problem.

A background thread opens the session (so a slow or failing open never delays control),
declares the publishers, the liveliness token and the config queryable, and every
``flush_period`` serialises what was queued to JSON and puts it. When the queue is full the
oldest sample is dropped and counted (``telemetry_dropped`` in the status; the ``seq`` gap shows
it to subscribers too). A session that cannot open is retried every ``retry_period`` while the
queued samples are discarded and counted (``telemetry_unsent``); a peer that vanishes or never
answers is noticed by polling the session's peer list. Each such problem is reported once
(``on_problem``, default: one line on stderr) when it starts, and once when it clears.

Key expressions and the fields of every payload, with their units, are in
:mod:`service.telemetry.schema`. The guidance telemetry sample, per control tick:

=========================================== ================= ====================================
fields                                      units             meaning
=========================================== ================= ====================================
``seq``                                     \\-                sample number (gaps: lost samples)
``t``, ``t_node``, ``t_ref``                s                 state time (vehicle clock), node
                                                              clock, time since reference start
``x``, ``y``, ``psi``                       m, m, rad         eta, psi not wrapped
``u``, ``v``, ``r``                         m/s, m/s, rad/s   nu
``x_d``, ``y_d``, ``psi_d``                 m, m, rad         eta_d
``x_e``, ``y_e``, ``psi_e``                 m, m, rad         tracking error, psi_e wrapped
``tau_cmd_surge``, ``_sway``, ``_yaw``      N, N, N m         commanded (the setpoint sent)
``tau_surge``, ``tau_sway``, ``tau_yaw``    N, N, N m         applied where known, else null
``bhat_surge``, ``bhat_sway``, ``bhat_yaw`` N, N, N m         disturbance estimate
``failsafe``, ``saturated``                 bool              setpoint flags
``overruns``, ``state_age``, ``lateness``   \\-, s, s          loop health
=========================================== ================= ====================================

Use
---
In the guidance service (``service.on_tick``/``on_status`` are its hooks)::

    with TelemetryPublisher(sysid, settings=SessionSettings(...), config=cfg_dict) as tel:
        service.on_tick.append(tel.tick_hook)
        service.on_status.append(tel.status_hook)
        service.run()

or by hand in a loop: ``tel.publish_tick(tick_sample(out, now, lateness=...))`` after each tick
and ``tel.publish_status(status_sample(node.status(now)))`` as often as convenient (changes go
out at once, the rest at 1 Hz). In the simulator::

    with SimTruthPublisher(sysid, settings=...) as sim_tel:
        sim_tel.publish(t, x, b, tau_applied=tau)   # each step
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Self, TypedDict, Unpack

import zenoh

from protocol.types import GuidanceStatus
from service.node import TickOutput
from service.telemetry import schema
from service.telemetry.session import (
    SessionSettings,
    TelemetryError,
    endpoints,
    open_session,
    peer_count,
    zenoh_message,
)

__all__ = [
    "DEFAULT_QUEUE_SIZE",
    "BackgroundPublisher",
    "EnqueueCost",
    "PublisherStats",
    "TelemetryPublisher",
    "software_version",
]

DEFAULT_QUEUE_SIZE = 1024  # [samples] per channel: about 10 s at 100 Hz
DEFAULT_FLUSH_PERIOD = 0.01  # [s] how often the background thread publishes what was queued
DEFAULT_STATUS_PERIOD = 1.0  # [s] status republished this often without a change
DEFAULT_RETRY_PERIOD = 5.0  # [s] between attempts to open a session that failed
DEFAULT_PEER_GRACE = 3.0  # [s] after opening, before "no peer reachable" is reported
PEER_POLL_PERIOD = 0.5  # [s] how often the peer list is checked
JOIN_TIMEOUT = 2.0  # [s] longest wait for the background thread on close
SOFTWARE = "marine-guidance"

Report = Callable[[str], None]


def software_version() -> str:
    """This software's version (``importlib.metadata``), or ``"unknown"`` when not installed."""
    try:
        return importlib.metadata.version(SOFTWARE)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _stderr(message: str) -> None:
    print(f"telemetry: {message}", file=sys.stderr, flush=True)


def _json_default(value: Any) -> Any:
    item = getattr(value, "item", None)  # numpy scalars
    if callable(item):
        v = item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    return str(value)


def encode(sample: Mapping[str, Any]) -> bytes:
    """A flat sample as compact JSON; NaN and infinite floats become null."""
    clean = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in sample.items()
    }
    return json.dumps(clean, separators=(",", ":"), default=_json_default).encode()


class _Channel:
    """One published key: its bounded queue, decimation countdown and sequence numbers.

    The control thread only appends to a ``deque`` with a ``maxlen`` (one atomic operation
    that also drops the oldest item when full) and the background thread only pops from it, so
    neither takes a lock. Each counter has one writer, so the drops are exact:
    ``seq - popped - len(queue)``.
    """

    __slots__ = (
        "countdown",
        "decimation",
        "key",
        "offered",
        "popped",
        "publisher",
        "queue",
        "sent",
        "seq",
    )

    def __init__(self, key: str, decimation: int, queue_size: int) -> None:
        self.key = key
        self.decimation = decimation
        self.countdown = 1  # the first sample is published
        self.seq = 0  # samples queued (control thread)
        self.offered = 0  # samples offered (control thread)
        self.popped = 0  # samples taken off the queue (background thread)
        self.sent = 0  # samples put on zenoh (background thread)
        self.queue: deque[tuple[int, Mapping[str, Any]]] = deque(maxlen=queue_size)
        self.publisher: zenoh.Publisher | None = None

    def due(self) -> bool:
        """Count one offer; whether it is one to keep (every ``decimation``-th): a caller
        builds the sample only then."""
        self.offered += 1
        self.countdown -= 1
        if self.countdown > 0:
            return False
        self.countdown = self.decimation
        return True

    def keep(self, sample: Mapping[str, Any]) -> None:
        """Queue a sample that `due` said to keep."""
        self.queue.append((self.seq, sample))
        self.seq += 1

    def offer(self, sample: Mapping[str, Any]) -> bool:
        if not self.due():
            return False
        self.keep(sample)
        return True

    def drain(self) -> list[tuple[int, Mapping[str, Any]]]:
        items = []
        pop = self.queue.popleft
        while True:
            try:
                items.append(pop())
            except IndexError:
                break
        self.popped += len(items)
        return items

    @property
    def dropped(self) -> int:
        return max(self.seq - self.popped - len(self.queue), 0)


class _Reporter:
    """Reports each problem once when it starts and once when it clears."""

    def __init__(self, report: Report) -> None:
        self._report = report
        self._active: set[str] = set()
        self.reported: list[str] = []

    def problem(self, kind: str, message: str) -> None:
        if kind in self._active:
            return
        self._active.add(kind)
        self._emit(message)

    def resolved(self, kind: str, message: str | None = None) -> None:
        if kind not in self._active:
            return
        self._active.discard(kind)
        if message:
            self._emit(message)

    def _emit(self, message: str) -> None:
        self.reported.append(message)
        with contextlib.suppress(Exception):  # a broken callback must not stop the thread
            self._report(message)


@dataclass(frozen=True, slots=True)
class PublisherStats:
    """Counters of a publisher since it started (all channels together).

    Attributes
    ----------
    offered : int
        Samples handed to the publish methods.
    queued : int
        Of those, samples kept after decimation.
    sent : int
        Samples put on zenoh.
    dropped : int
        Samples dropped because a queue was full.
    unsent : int
        Samples discarded while no session was open.
    errors : int
        Puts that failed.
    peers : int
        Zenoh peers and routers connected at the last check.
    session_open : bool
        Whether the session is open.
    """

    offered: int
    queued: int
    sent: int
    dropped: int
    unsent: int
    errors: int
    peers: int
    session_open: bool


@dataclass(frozen=True, slots=True)
class EnqueueCost:
    """Cost a publish call adds to the control thread, from :meth:`measure_enqueue_cost`.

    Attributes
    ----------
    mean_s, max_s : float
        Mean and largest time of one call [s].
    calls : int
        Calls timed.
    """

    mean_s: float
    max_s: float
    calls: int


class PublisherOptions(TypedDict, total=False):
    """The keyword arguments every publisher takes (:class:`TelemetryPublisher`'s parameters)."""

    settings: SessionSettings | None
    session: zenoh.Session | None
    decimation: int
    queue_size: int
    on_problem: Report | None
    flush_period: float  # [s]
    retry_period: float  # [s]
    peer_grace: float  # [s]


class BackgroundPublisher:
    """Session, background thread, queues and problem reporting shared by the publishers."""

    role = ""  # key segment: "guidance" or "sim"

    def __init__(
        self,
        sysid: int,
        *,
        settings: SessionSettings | None = None,
        session: zenoh.Session | None = None,
        decimation: int = 1,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        on_problem: Report | None = None,
        flush_period: float = DEFAULT_FLUSH_PERIOD,
        retry_period: float = DEFAULT_RETRY_PERIOD,
        peer_grace: float = DEFAULT_PEER_GRACE,
    ) -> None:
        if not 0 <= sysid <= 255:
            raise ValueError(f"sysid must be a MAVLink system id in [0, 255], got {sysid}")
        if decimation < 1:
            raise ValueError(f"decimation must be at least 1, got {decimation}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be at least 1, got {queue_size}")
        self.sysid = sysid
        self.settings = settings or SessionSettings()
        self.decimation = decimation
        self.queue_size = queue_size
        self.flush_period = flush_period
        self.retry_period = retry_period
        self.peer_grace = peer_grace
        self._shared_session = session
        self._reporter = _Reporter(on_problem or _stderr)
        self._channels: dict[str, _Channel] = {}
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        self._sent = 0
        self._unsent = 0
        self._errors = 0
        self._peers = 0
        self._had_peer = False

    # Life cycle ---------------------------------------------------------------------------

    def start(self) -> Self:
        """Start the background thread (returns at once; the session opens there)."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._run, name=f"telemetry-{self.role}-{self.sysid}", daemon=True
            )
            self._thread.start()
        return self

    def close(self) -> None:
        """Publish what is queued, undeclare everything and close an owned session."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT)
            if self._thread.is_alive():  # inside a zenoh call that has not returned
                self._reporter.problem(
                    "close", f"the telemetry thread did not stop within {JOIN_TIMEOUT:g} s "
                    "(a zenoh call had not returned); left behind"
                )  # fmt: skip
            self._thread = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_ready(self, timeout: float) -> bool:
        """Wait up to ``timeout`` [s] until the session is open and everything is declared."""
        return self._ready.wait(timeout)

    @property
    def problems(self) -> tuple[str, ...]:
        """Every message reported so far, in order."""
        return tuple(self._reporter.reported)

    def stats(self) -> PublisherStats:
        """Counters since start."""
        chans = self._channels.values()
        return PublisherStats(
            offered=sum(c.offered for c in chans),
            queued=sum(c.seq for c in chans),
            sent=self._sent,
            dropped=sum(c.dropped for c in chans),
            unsent=self._unsent,
            errors=self._errors,
            peers=self._peers,
            session_open=self._session is not None,
        )

    def measure_enqueue_cost(self, sample: Mapping[str, Any], n: int = 1000) -> EnqueueCost:
        """Time ``2 n`` real publish calls of ``sample``; they are published like any other.

        The mean comes from ``n`` back-to-back calls, the maximum from ``n`` calls timed one
        by one. This is what telemetry adds to a control tick, building the sample aside
        (time :func:`~service.telemetry.schema.tick_sample` for that).
        """
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        publish = self._primary
        clock = time.perf_counter
        t0 = clock()
        for _ in range(n):
            publish(sample)
        mean = (clock() - t0) / n
        worst = 0.0
        for _ in range(n):
            t1 = clock()
            publish(sample)
            worst = max(worst, clock() - t1)
        return EnqueueCost(mean_s=mean, max_s=worst, calls=2 * n)

    def _primary(self, sample: Mapping[str, Any]) -> bool:
        """The publish method a control tick calls (timed by :meth:`measure_enqueue_cost`)."""
        raise NotImplementedError

    # Background thread ---------------------------------------------------------------------

    def _add_channel(self, channel: str, decimation: int = 1) -> _Channel:
        chan = _Channel(schema.key(self.sysid, channel), decimation, self.queue_size)
        self._channels[channel] = chan
        return chan

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with contextlib.ExitStack() as stack:
                    session = self._shared_session
                    if session is None:
                        session = stack.enter_context(open_session(self.settings))
                    self._declare(session, stack)
                    self._reporter.resolved("open", "zenoh session open")
                    self._session = session
                    self._ready.set()
                    try:
                        self._serve(session)
                    finally:
                        self._flush(session)  # what was queued before the stop
                        self._session = None
                return
            except TelemetryError as exc:
                self._reporter.problem(
                    "open", f"{exc}; control continues without telemetry, retrying"
                )
            except zenoh.ZError as exc:
                self._reporter.problem(
                    "open",
                    f"cannot declare on zenoh: {zenoh_message(exc)}; control continues, retrying",
                )
            deadline = time.monotonic() + self.retry_period
            while not self._stop.wait(self.flush_period) and time.monotonic() < deadline:
                self._discard()
            self._discard()

    def _serve(self, session: zenoh.Session) -> None:
        opened = time.monotonic()
        next_peer_check = opened
        connect = tuple(endpoints(self.settings)) if self._shared_session is None else ()
        while not self._stop.wait(self.flush_period):
            now = time.monotonic()
            self._flush(session)
            self._periodic(session, now)
            if now >= next_peer_check:
                next_peer_check = now + PEER_POLL_PERIOD
                self._check_peers(session, now - opened, connect)

    def _check_peers(
        self, session: zenoh.Session, since_open: float, connect: tuple[str, ...]
    ) -> None:
        try:
            n = peer_count(session)
        except zenoh.ZError:
            return
        self._peers = n
        if n > 0:
            self._had_peer = True
            self._reporter.resolved("no_peer", "zenoh peer connected")
            self._reporter.resolved("peer_lost", "zenoh peer connected again")
        elif self._had_peer:
            self._reporter.problem(
                "peer_lost", "zenoh peers gone; control continues, telemetry reaches nobody"
            )
        elif connect and since_open >= self.peer_grace:
            self._reporter.problem(
                "no_peer",
                f"no zenoh peer reachable at {', '.join(connect)} after {self.peer_grace:g} s; "
                "control continues, still trying",
            )

    def _put(self, publisher: zenoh.Publisher | None, payload: bytes) -> bool:
        if publisher is None:
            return False
        try:
            publisher.put(payload)
        except zenoh.ZError as exc:
            self._errors += 1
            self._reporter.problem("put", f"zenoh put failed: {zenoh_message(exc)}")
            return False
        self._sent += 1
        self._reporter.resolved("put")
        return True

    def _flush(self, session: zenoh.Session) -> None:
        for chan in self._channels.values():
            for seq, sample in chan.drain():
                if self._put(chan.publisher, encode({"seq": seq, **sample})):
                    chan.sent += 1

    def _discard(self) -> None:
        for chan in self._channels.values():
            self._unsent += len(chan.drain())

    # Subclass hooks ------------------------------------------------------------------------

    def _declare(self, session: zenoh.Session, stack: contextlib.ExitStack) -> None:
        """Declare publishers, token and queryables; register their undeclaration."""
        for chan in self._channels.values():
            chan.publisher = stack.enter_context(
                session.declare_publisher(chan.key, encoding=zenoh.Encoding.APPLICATION_JSON)
            )
        stack.callback(self._forget_publishers)
        stack.enter_context(
            session.liveliness().declare_token(schema.key(self.sysid, f"{self.role}/alive"))
        )

    def _forget_publishers(self) -> None:
        for chan in self._channels.values():
            chan.publisher = None

    def _periodic(self, session: zenoh.Session, now: float) -> None:
        """Called every flush period with the session open."""


class TelemetryPublisher(BackgroundPublisher):
    """The guidance service's telemetry, status, liveliness token and config queryable.

    Parameters
    ----------
    sysid : int
        The vessel's MAVLink system id (the ``<sysid>`` of the key expressions).
    settings : SessionSettings, optional
        How to open the session (default: peer on loopback, see
        :mod:`service.telemetry.session`). Ignored when ``session`` is given.
    session : zenoh.Session, optional
        An open session to use instead (not closed by the publisher).
    config : mapping, optional
        The active configuration, returned by the ``guidance/config`` queryable (JSON-able;
        other values are sent as strings).
    actuators : callable, optional
        Answers the ``guidance/actuators`` queryable: given the query's parameters
        (``lose=NAME``, ``restore=NAME`` or none), the reply (`service.operator`); it may
        block until the control loop has taken the request. None: no such queryable.
    decimation : int
        Publish every ``decimation``-th :meth:`publish_tick` sample (1: every tick).
    queue_size : int
        Samples kept per channel before the oldest is dropped.
    on_problem : callable, optional
        ``on_problem(message)`` for each problem, once (default: a line on stderr).
    flush_period : float
        Interval of the background thread [s].
    retry_period : float
        Interval between attempts to open a session [s].
    peer_grace : float
        Time after opening before an unanswered connect endpoint is reported [s].
    status_period : float
        Interval at which the status is republished without a change [s].
    """

    role = "guidance"

    def __init__(
        self,
        sysid: int,
        *,
        config: Mapping[str, Any] | None = None,
        status_period: float = DEFAULT_STATUS_PERIOD,
        actuators: Callable[[Mapping[str, str]], Mapping[str, Any]] | None = None,
        **options: Unpack[PublisherOptions],
    ) -> None:
        super().__init__(sysid, **options)
        self.config = dict(config or {})
        self.actuators = actuators
        self.status_period = status_period
        self._telemetry = self._add_channel(schema.TELEMETRY, self.decimation)
        queue_size = max(self.queue_size // 16, 8)
        self._status = _Channel(schema.key(sysid, schema.STATUS), 1, queue_size)
        self._status_latest: Mapping[str, Any] = {}
        self._status_change_key: tuple[Any, ...] | None = None
        self._status_seq = 0
        self._next_status = 0.0
        self._config_reply = self._config_payload()

    # Control-thread API ---------------------------------------------------------------------

    def publish_tick(self, sample: Mapping[str, Any]) -> bool:
        """Queue one tick's telemetry (see :func:`~service.telemetry.schema.tick_sample`).

        Never blocks and never raises for a network problem. The mapping is kept, not copied:
        do not change it afterwards. Returns False when decimation skipped it.
        """
        return self._telemetry.offer(sample)

    def publish_status(self, sample: Mapping[str, Any]) -> None:
        """Offer the latest status (see :func:`~service.telemetry.schema.status_sample`).

        A change of mode, arming, failsafe or link is published at once; otherwise the latest
        status goes out every ``status_period``. Cheap enough to call every tick.
        """
        change = tuple(sample.get(k) for k in schema.CHANGE_FIELDS)
        self._status_latest = sample
        if change != self._status_change_key:
            self._status_change_key = change
            self._status.queue.append((0, sample))

    def _primary(self, sample: Mapping[str, Any]) -> bool:
        return self.publish_tick(sample)

    def tick_hook(self, out: TickOutput, now: float, timing: Any) -> None:
        """``GuidanceService.on_tick`` hook: publish the tick (``timing`` is a ``TickTiming``)."""
        if self._telemetry.due():  # a sample is built only for the ticks that are sent
            self._telemetry.keep(schema.tick_sample_from_timing(out, now, timing))

    def status_hook(self, status: GuidanceStatus) -> None:
        """``GuidanceService.on_status`` hook: offer the status."""
        self.publish_status(schema.status_sample(status))

    # Background thread ---------------------------------------------------------------------

    def _config_payload(self) -> bytes:
        reply = {
            "sysid": self.sysid,
            "software": SOFTWARE,
            "version": software_version(),
            "config": self.config,
            "telemetry": {"decimation": self.decimation, "queue_size": self.queue_size},
            "units": {ch: dict(units) for ch, units in schema.UNITS.items()},
        }
        return json.dumps(reply, default=_json_default).encode()

    def _declare(self, session: zenoh.Session, stack: contextlib.ExitStack) -> None:
        super()._declare(session, stack)
        self._status.publisher = stack.enter_context(
            session.declare_publisher(self._status.key, encoding=zenoh.Encoding.APPLICATION_JSON)
        )
        stack.callback(setattr, self._status, "publisher", None)
        config_key = schema.key(self.sysid, schema.CONFIG)
        payload = self._config_reply

        def reply(query: zenoh.Query) -> None:
            query.reply(config_key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)

        stack.enter_context(session.declare_queryable(config_key, reply))
        answer = self.actuators
        if answer is not None:
            actuators_key = schema.key(self.sysid, schema.ACTUATORS)

            def reply_actuators(query: zenoh.Query) -> None:
                pairs: Any = query.parameters  # iterates (key, value); the stubs say otherwise
                parameters = {str(k): str(v) for k, v in pairs}
                body = answer(parameters)
                payload = json.dumps(body).encode()
                if "error" in body:
                    query.reply_err(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
                else:
                    query.reply(actuators_key, payload, encoding=zenoh.Encoding.APPLICATION_JSON)

            stack.enter_context(session.declare_queryable(actuators_key, reply_actuators))

    def _status_payload(self, sample: Mapping[str, Any]) -> bytes:
        s = dict.fromkeys(name for name, _ in schema.STATUS_FIELDS)
        s.update(sample)
        s["seq"] = self._status_seq
        self._status_seq += 1
        stats = self.stats()
        s["telemetry_sent"] = self._telemetry.sent
        s["telemetry_dropped"] = stats.dropped
        s["telemetry_unsent"] = stats.unsent
        s["zenoh_peers"] = stats.peers
        return encode(s)

    def _flush(self, session: zenoh.Session) -> None:
        super()._flush(session)
        changes = self._status.drain()
        for _, sample in changes:
            self._put(self._status.publisher, self._status_payload(sample))
        if changes:
            self._next_status = time.monotonic() + self.status_period

    def _periodic(self, session: zenoh.Session, now: float) -> None:
        if now >= self._next_status:
            self._next_status = now + self.status_period
            self._put(self._status.publisher, self._status_payload(self._status_latest))

    def _discard(self) -> None:
        super()._discard()
        self._status.drain()
