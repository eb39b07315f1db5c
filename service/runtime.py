"""The guidance service's I/O loop: a :class:`~service.session.GuidanceSession` on a MAVLink link.

The loop is a thin shell: it waits on the link's file descriptor until the session's next
wake-up, decodes what arrived with the vehicle profile's codec (:mod:`service.vehicles`), hands
the events to the session, and sends what :meth:`~service.session.GuidanceSession.poll` returns.
Everything that decides (discovery, arming, the schedule, lockstep answers, failsafe) lives in
the session, tested without sockets; see :mod:`service.session` for the clocks and modes.

Hooks
-----
``service.on_tick`` holds callables ``hook(tick_output, now, timing)`` run after each setpoint
is sent (``now`` on the node clock [s], ``timing`` a `TickTiming`); ``service.on_status`` holds
callables ``hook(status)`` run after each GUIDANCE_STATUS is sent. Hooks run in the control
loop, so they must be quick (a publisher hands the data to its own thread). An exception from a
hook is counted and reported once per hook; it never stops control.

Errors
------
Nothing that arrives on the link stops the loop: a message that fails decoding counts as
rejected, socket errors on send and receive are counted per kind and reported once per kind
(`service.reporting`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import threading
import time
from collections.abc import Callable
from typing import Any

from protocol.mavlink import peer_binding
from protocol.types import GuidanceStatus, MessageRejected
from service.config.guidance import GuidanceConfig
from service.core.actuation import AllocatedActuation
from service.events import Actuate, PeerReport, Status, Ticked
from service.link import LinkSettings
from service.node import TickOutput
from service.operator import OperatorRequests
from service.options import DEFAULT_HEARTBEAT_TIMEOUT, DEFAULT_STATUS_RATE, ServiceOptions
from service.schedule import EARLY_TICK_WINDOW
from service.session import GuidanceSession
from service.timing import TickTiming, TimingLog
from service.vehicles import profile

__all__ = [
    "DEFAULT_HEARTBEAT_TIMEOUT",
    "DEFAULT_STATUS_RATE",
    "EARLY_TICK_WINDOW",
    "GuidanceService",
    "ServiceOptions",
    "StatusHook",
    "TickHook",
    "TickTiming",
    "TimingLog",
]

MAX_WAIT = 0.05  # [s] longest single wait, so a stop request is seen promptly
MAX_DRAIN = 1000  # [-] messages handled per wake-up before the schedule is checked again
EMPTY_WAKEUPS_BEFORE_BACKOFF = 8  # [-] readable-but-empty wake-ups in a row before backing off
BACKOFF = 1.0e-3  # [s] pause after that many (e.g. a closed TCP peer), to avoid spinning
NO_FD_POLL = 1.0e-3  # [s] polling interval on a link without a file descriptor

log = logging.getLogger("guidance")

TickHook = Callable[[TickOutput, float, TickTiming], None]
StatusHook = Callable[[GuidanceStatus], None]


class GuidanceService:
    """A guidance session served on a MAVLink link.

    Parameters
    ----------
    config : GuidanceConfig
        The guidance settings (model, gains, rate, reference, limits).
    link : LinkSettings
        Connection string and MAVLink ids; the link is opened here.
    options : ServiceOptions, optional
        Arming, lockstep, timeouts and rates.
    vehicle : str
        The vehicle profile (`service.vehicles.PROFILES`): ``sitl`` (ours) or ``ardupilot``.

    Attributes
    ----------
    session : GuidanceSession
        Everything that decides; ``node``, ``timing``, ``clock``, ``phase`` are its.
    link : pymavlink.mavutil.mavfile
        The open link.
    on_tick, on_status : list
        Hooks (module notes).

    Raises
    ------
    protocol.mavlink.LinkError
        If the link cannot be opened.
    ValueError
        If an option or id is out of range.
    """

    def __init__(
        self,
        config: GuidanceConfig,
        link: LinkSettings,
        options: ServiceOptions | None = None,
        *,
        vehicle: str = "sitl",
    ) -> None:
        options = options if options is not None else ServiceOptions()
        options.validate()
        self.options = options
        self.config = config
        self.settings = link
        self.on_tick: list[TickHook] = []
        self.on_status: list[StatusHook] = []
        codec_class = profile(vehicle)
        actuation = codec_class.actuation(config)  # before the link: it may refuse the config
        self.link: Any = link.open(options.heartbeat_timeout)
        self.peer = peer_binding(self.link)  # None on serial and tcp links
        target = (link.target_system, link.target_component)
        own = (link.own_system, link.component_id)
        self.session = GuidanceSession(
            config, options, codec_class.traits, target=target, logger=log, actuation=actuation
        )
        self.codec = codec_class(
            self.link.mav, target, own, reports=self.session.reports,
            readings=config.estimator is not None,
        )  # fmt: skip
        if self.peer is not None:
            self.session.peer_info = self._peer_info
        self.node = self.session.node
        self.counters = self.session.counters
        self.timing = self.session.timing
        self.clock = self.session.clock
        self.phase_lock = self.session.phase_lock
        self._reports = self.session.reports
        self._closed = False
        self._empty_wakeups = 0
        allocated = actuation if isinstance(actuation, AllocatedActuation) else None
        # From shore (service.operator), taken before a tick
        self.requests = OperatorRequests(None if allocated is None else allocated.allocator)

    @property
    def errors(self) -> dict[str, int]:
        """Problems counted so far, per kind (socket errors, rejected fields, hook failures)."""
        return self.session.errors

    @property
    def resends(self) -> int:
        """Lockstep answers sent again for a repeated state."""
        return self.session.counters.resends

    def run(self, stop: threading.Event, duration: float | None = None) -> None:
        """Serve until ``stop`` is set or ``duration`` [s, wall] has passed.

        Ends, however it ends, by sending one failsafe (zero-force) setpoint. The link stays
        open (see `close`).
        """
        session = self.session
        start = time.monotonic()
        end = math.inf if duration is None else start + duration
        session.start(start)
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                for request in self.requests.take():
                    session.reconfigure(request)
                self._send_all(session.poll(now))
                wake = min(end, now + MAX_WAIT, session.next_wakeup())
                self._wait(wake)
                if self.peer is not None and self.peer.peer is None:
                    # No peer yet: poll even when nothing is readable, so that the peer rule
                    # can close a tcpin connection that stays silent and unproven.
                    self._drain(wake)
        finally:
            self._send_all(session.stop(time.monotonic()))

    def close(self) -> None:
        """Close the link (idempotent)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(OSError):
                self.link.close()

    def __enter__(self) -> GuidanceService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # Receiving ------------------------------------------------------------------------------

    def _wait(self, until: float) -> None:
        """Handle incoming messages until monotonic time ``until`` [s] (or an early tick)."""
        session = self.session
        while True:
            remaining = until - time.monotonic()
            if remaining <= 0.0:
                return
            fd = getattr(self.link, "fd", None)  # a tcpin link's changes with its connection
            if fd is None:
                time.sleep(min(remaining, NO_FD_POLL))
                self._drain(until)
                continue
            try:
                readable, _, _ = select.select([fd], [], [], remaining)
            except (OSError, ValueError) as exc:
                self._reports.add("receive error", exc)
                time.sleep(remaining)
                return
            if not readable:
                return
            if self._drain(until) > 0:
                self._empty_wakeups = 0
                now = time.monotonic()
                self._send_all(session.poll(now))
                if session.schedule.early_tick_due(now):
                    return
            else:
                self._empty_wakeups += 1
                if self._empty_wakeups >= EMPTY_WAKEUPS_BEFORE_BACKOFF:
                    time.sleep(min(remaining, BACKOFF))

    def _drain(self, until: float = math.inf) -> int:
        """Handle pending messages, at most `MAX_DRAIN` and only until monotonic time ``until``
        (so that a flood cannot hold a tick past its deadline); return how many."""
        n = 0
        session = self.session
        for request in self.requests.take():  # before the tick these messages may bring
            session.reconfigure(request)
        recv, decode, receive = self.link.recv_msg, self.codec.decode, session.receive
        while n < MAX_DRAIN and (n == 0 or time.monotonic() < until):
            try:
                msg = recv()
            except OSError as exc:
                self._reports.add("receive error", exc)
                break
            except Exception as exc:  # a parser failure must not stop control
                self._reports.add("receive failure", repr(exc))
                self.counters.count_rejected()
                break
            if msg is None:
                break
            n += 1
            try:
                now = time.monotonic()
                for event in decode(msg):
                    receive(event, now)
            except Exception as exc:  # one bad message must not stop control
                self._reports.add(f"failure handling {msg.get_type()}", repr(exc))
            self._send_all(session.take_outputs())  # a lockstep answer goes out at once
        if self.peer is not None and self.peer.events:
            rule = self.peer.rule
            for peer_event in self.peer.take_events():
                report = PeerReport(peer_event.describe(rule), peer_event.kind == "peer")
                self.session.receive(report, time.monotonic())
        return n

    def _handle(self, msg: Any, now: float) -> None:
        """Decode one message and hand its events to the session (tests feed messages here)."""
        for event in self.codec.decode(msg):
            self.session.receive(event, now)

    def _peer_info(self) -> tuple[str | None, int, int]:
        assert self.peer is not None
        return self.peer.figures()["peer"], self.peer.changes, self.peer.dropped.total()

    # Sending --------------------------------------------------------------------------------

    def _send_all(self, outputs: list[Any]) -> None:
        for output in outputs:
            if isinstance(output, Ticked):
                for hook in self.on_tick:
                    try:
                        hook(output.out, output.now, output.timing)
                    except Exception as exc:  # a hook must never stop control
                        self._reports.add(f"tick hook {_name(hook)} failed", repr(exc))
                continue
            try:
                messages = self.codec.encode(output)
            except MessageRejected as exc:
                self._reports.add(f"{type(output).__name__.lower()} not sendable", exc)
                continue
            what = "setpoint" if isinstance(output, Actuate) else type(output).__name__.lower()
            for msg in messages:
                try:
                    self.link.mav.send(msg)
                except OSError as exc:
                    self._reports.add(f"send error ({what})", exc)
            if isinstance(output, Status):
                for status_hook in self.on_status:
                    try:
                        status_hook(output.status)
                    except Exception as exc:  # a hook must never stop control
                        self._reports.add(f"status hook {_name(status_hook)} failed", repr(exc))


def _name(hook: object) -> str:
    return str(getattr(hook, "__qualname__", None) or repr(hook))
