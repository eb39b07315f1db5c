"""The guidance service's I/O loop: a :class:`~service.node.GuidanceNode` on a MAVLink link.

:class:`GuidanceService` owns the link and the node. It sends HEARTBEAT at 1 Hz, waits for the
target vehicle's HEARTBEAT, arms the vehicle, feeds decoded ODOMETRY to the node, ticks it and
sends the GUIDANCE_FORCE_SETPOINT it returns, reports GUIDANCE_STATUS and STATUSTEXT, and stops
with one failsafe setpoint.

Clocks and modes
----------------
Real time (default)
    The node clock is ``time.monotonic()`` [s]. Tick ``k`` is due at ``start + k T``; between
    deadlines the loop waits on the link's file descriptor with ``select()`` and drains every
    pending message, so a tick uses the freshest state. A tick that wakes more than one period
    late counts the deadlines it skipped (``GuidanceNode.on_overrun``) and the schedule jumps to
    the next future deadline: no burst of catch-up ticks, no drift.
Lockstep (``lockstep=True``)
    The node clock is the vehicle's (``VesselState.time_s``). There is no timer: each new
    ODOMETRY is ticked at once and answered with one setpoint. A repeat of the state already
    answered is ignored, unless it comes more than `LOCKSTEP_RESEND_AFTER` after the answer
    (the answer may have been lost); then the same setpoint (same ``seq``) is sent again and
    the controller is not ticked twice.

Heartbeats, status and arming always run on the monotonic (wall) clock.

Time alignment (real time)
--------------------------
Once the vehicle is connected the service sends TIMESYNC requests and keeps an estimate of the
vehicle's clock (`service.timesync.ClockSync`); it asks for ODOMETRY at the control rate
(MAV_CMD_SET_MESSAGE_INTERVAL) and nudges its tick schedule so that each tick comes just after a
state arrives (`service.timesync.PhaseLock`: the rate stays fixed, the phase moves); a fresh
state that arrives less than `EARLY_TICK_WINDOW` before the deadline is ticked at once, so it
does not wait for the timer (the tick's ``lateness`` is then slightly negative). Each tick
then knows when its state was sampled (on our clock) and when its force will act (now plus
half the median round trip), passes both to the node, which predicts the state to that moment,
and reports both figures (``state_age`` since sampling and ``time_to_act``) in telemetry, status
and ``--stats``. Until the first TIMESYNC answer the tick runs as without alignment.

Hooks
-----
``service.on_tick`` holds callables ``hook(tick_output, now, timing)`` run after each setpoint
is sent (``now`` on the node clock [s], ``timing`` a `TickTiming`); ``service.on_status`` holds
callables ``hook(status)`` run after each GUIDANCE_STATUS is sent. Hooks run in the control
loop, so they must be quick (a publisher should hand the data to its own thread). An exception
from a hook is counted and reported once per hook; it never stops control.

Errors
------
Nothing that arrives on the link stops the loop: a message that fails decoding counts as
rejected (``GuidanceStatus.rejected``; with a signing key, one that fails MAVLink 2 signing
also counts in ``rejected_signature``, see :mod:`protocol.signing`), and socket errors on send
and receive are counted per kind (`GuidanceService.errors`) and reported once per kind on the
log (stderr by default).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.mapping import (
    decode_odometry,
    encode_force_setpoint,
    encode_guidance_status,
)
from protocol.mavlink import GUIDANCE_COMPONENT, dialect, open_link, peer_binding
from protocol.peer import DEFAULT_PEER_TIMEOUT, PeerRule
from protocol.signing import enable_signing, rejection_of, signature_counts
from protocol.types import (
    ForceSetpoint,
    GuidanceMode,
    GuidanceStatus,
    MessageRejected,
    VesselState,
)
from service.config.guidance import GuidanceConfig
from service.node import DEFAULT_STATE_TIMEOUT_TICKS, GuidanceNode, TickOutput
from service.telemetry.session import SessionSettings
from service.timesync import ClockSync, PhaseLock

__all__ = [
    "DEFAULT_COMPONENT_ID",
    "DEFAULT_HEARTBEAT_TIMEOUT",
    "DEFAULT_STATUS_RATE",
    "DEFAULT_TARGET_COMPONENT",
    "DEFAULT_TARGET_SYSTEM",
    "GuidanceService",
    "LinkSettings",
    "ServiceOptions",
    "StatusHook",
    "TickHook",
    "TickTiming",
    "TimingLog",
    "main",
]

DEFAULT_TARGET_SYSTEM = 1  # [-] the vehicle's MAVLink system id
DEFAULT_TARGET_COMPONENT = dialect.MAV_COMP_ID_AUTOPILOT1  # [-] the vehicle's autopilot
DEFAULT_COMPONENT_ID = GUIDANCE_COMPONENT  # [-] our component id (191)
DEFAULT_STATUS_RATE = 2.0  # [Hz] GUIDANCE_STATUS rate, wall clock
# [s] vehicle lost after this long without its HEARTBEAT; also when the link may follow another
# address that proves itself the vehicle (the peer rule, `protocol.peer`)
DEFAULT_HEARTBEAT_TIMEOUT = DEFAULT_PEER_TIMEOUT
HEARTBEAT_PERIOD = 1.0  # [s] our HEARTBEAT interval
ARM_RETRY_PERIOD = 0.5  # [s] interval between ARM commands until acknowledged
INTERVAL_RETRY_PERIOD = 0.5  # [s] between MAV_CMD_SET_MESSAGE_INTERVAL tries until answered
INTERVAL_TRIES = 10  # [-] tries before giving up (an autopilot that never answers)
LOCKSTEP_RESEND_AFTER = 0.04  # [s] wall: a repeated, answered state older than this is re-answered
# The vehicle's clock went back (it restarted, or the latest state was a forgery from the
# future) once this many states in a row are older than the latest and keep to one clock ...
VEHICLE_RESTART_STATES = 5  # [-]
VEHICLE_RESTART_CONFIRM = 0.15  # [s] wall ... for this long at least (a burst is a forgery)
MAX_WAIT = 0.05  # [s] longest single wait, so a stop request is seen promptly
# [s] a fresh state this close before the tick's deadline is used at once: the tick comes early
# rather than leave the state waiting (the deadlines keep the fixed rate; the phase lock keeps
# them just after the states) ...
EARLY_TICK_WINDOW = 1.0e-3
EARLY_TICK_SPACING = 0.5  # [periods] ... but never sooner than this after the previous tick
MAX_DRAIN = 1000  # [-] messages handled per wake-up before the schedule is checked again
EMPTY_WAKEUPS_BEFORE_BACKOFF = 8  # [-] readable-but-empty wake-ups in a row before backing off
BACKOFF = 1.0e-3  # [s] pause after that many (e.g. a closed TCP peer), to avoid spinning
NO_FD_POLL = 1.0e-3  # [s] polling interval on a link without a file descriptor
DEFAULT_TIMING_CAPACITY = 2**17  # [ticks] timing figures kept: about 22 min at 100 Hz
STATUSTEXT_LENGTH = 50  # [chars] STATUSTEXT.text size
MS_PER_S = 1000.0  # [ms/s]

Log = Callable[[str], None]


@dataclass(frozen=True, slots=True)
class TickTiming:
    """Timing of one tick that produced a setpoint, on the service's monotonic clock.

    Attributes
    ----------
    wake : float
        When the tick ran [s].
    deadline : float
        When it was due [s]; in lockstep, when its state arrived.
    lateness : float
        ``wake - deadline`` [s]: the tick's scheduling jitter (lockstep: receive-to-tick delay).
    jitter : float
        Interval since the previous tick minus the control period [s]; NaN for the first tick
        and in lockstep (the vehicle sets the pace).
    state_age : float
        Time since the state the tick used arrived [s].
    missed : int
        Deadlines skipped just before this tick (a late wake-up).
    overruns : int
        Deadlines skipped since start.
    time_to_act : float
        From the tick to the moment its force acts on the vehicle [s]: half the median TIMESYNC
        round trip in real time (NaN before the clocks are synced), 0 in lockstep (the
        vehicle steps on the setpoint).
    """

    wake: float
    deadline: float
    lateness: float
    jitter: float
    state_age: float
    missed: int
    overruns: int
    time_to_act: float = math.nan


TickHook = Callable[[TickOutput, float, TickTiming], None]
StatusHook = Callable[[GuidanceStatus], None]


class TimingLog:
    """The latest ``capacity`` ticks' lateness, jitter and state age, for benchmarks.

    Parameters
    ----------
    capacity : int
        Ticks kept (a ring buffer: older ones are overwritten).
    """

    def __init__(self, capacity: int = DEFAULT_TIMING_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.count = 0  # ticks recorded since start
        # rows: lateness, jitter, state age, time to act [s]
        self._data = np.full((4, capacity), np.nan)

    def record(self, timing: TickTiming) -> None:
        """Add one tick."""
        i = self.count % self.capacity
        self._data[0, i] = timing.lateness
        self._data[1, i] = timing.jitter
        self._data[2, i] = timing.state_age
        self._data[3, i] = timing.time_to_act
        self.count += 1

    def _column(self, row: int) -> np.ndarray:
        n = min(self.count, self.capacity)
        if self.count <= self.capacity:
            return self._data[row, :n].copy()
        i = self.count % self.capacity
        return np.concatenate((self._data[row, i:], self._data[row, :i]))

    def lateness(self) -> np.ndarray:
        """Lateness of the kept ticks, oldest first [s]."""
        return self._column(0)

    def jitter(self) -> np.ndarray:
        """Interval minus period of the kept ticks, oldest first [s] (NaN where undefined)."""
        return self._column(1)

    def state_age(self) -> np.ndarray:
        """State age at use of the kept ticks, oldest first [s]."""
        return self._column(2)

    def time_to_act(self) -> np.ndarray:
        """Time from tick to action of the kept ticks, oldest first [s] (NaN where unknown)."""
        return self._column(3)

    def figures(self) -> dict[str, Any]:
        """Percentiles (p50, p99, max) of lateness, jitter, state age and time to act [ms]."""

        def stats(values: np.ndarray) -> dict[str, float | None]:
            values = values[np.isfinite(values)]
            if values.size == 0:
                return {"p50_ms": None, "p99_ms": None, "max_ms": None}
            p50, p99 = np.percentile(values, [50.0, 99.0]) * MS_PER_S
            return {
                "p50_ms": float(p50),
                "p99_ms": float(p99),
                "max_ms": float(values.max() * MS_PER_S),
            }

        return {
            "ticks": self.count,
            "lateness": stats(self.lateness()),
            "jitter": stats(self.jitter()),
            "state_age": stats(self.state_age()),
            "time_to_act": stats(self.time_to_act()),
        }

    def summary(self) -> str:
        """One line: percentiles of lateness and state age [ms]."""
        if self.count == 0:
            return "no ticks"

        def stats(values: np.ndarray) -> str:
            values = values[np.isfinite(values)]
            if values.size == 0:
                return "n/a"
            p50, p99 = np.percentile(values, [50.0, 99.0]) * MS_PER_S
            return f"p50 {p50:.2f} / p99 {p99:.2f} / max {values.max() * MS_PER_S:.2f} ms"

        return (
            f"{self.count} ticks; lateness {stats(self.lateness())}; "
            f"state age {stats(self.state_age())}"
        )


@dataclass(frozen=True, slots=True)
class LinkSettings:
    """Where and as whom the service talks MAVLink.

    Attributes
    ----------
    connection : str
        A pymavlink connection string (see `protocol.mavlink.open_link`).
    target_system, target_component : int
        The vehicle's system and component ids.
    system_id : int or None
        Our system id; None: the target's (a companion computer shares its vehicle's id).
    component_id : int
        Our component id.
    baud : int
        Serial baud rate [bit/s]; ignored for network links.
    signing_key : bytes or None
        MAVLink 2 signing key (32 bytes, see `protocol.signing.load_key`): sign everything
        sent and accept only frames signed with it. None: no signing.
    """

    connection: str
    target_system: int = DEFAULT_TARGET_SYSTEM
    target_component: int = DEFAULT_TARGET_COMPONENT
    system_id: int | None = None
    component_id: int = DEFAULT_COMPONENT_ID
    baud: int = 115200
    signing_key: bytes | None = field(default=None, repr=False)

    @property
    def own_system(self) -> int:
        """Our system id."""
        return self.target_system if self.system_id is None else self.system_id

    def open(self, peer_timeout: float = DEFAULT_PEER_TIMEOUT) -> Any:
        """Open the link (raises `protocol.mavlink.LinkError` naming the connection).

        A listening link follows the address that proves itself the target vehicle with its
        HEARTBEAT, and another only after ``peer_timeout`` [s] of silence (`protocol.peer`).
        """
        link = open_link(
            self.connection,
            source_system=self.own_system,
            source_component=self.component_id,
            baud=self.baud,
            peer=PeerRule(self.target_system, self.target_component, peer_timeout),
        )
        if self.signing_key is not None:
            enable_signing(link, self.signing_key)
        return link


@dataclass(frozen=True, slots=True)
class ServiceOptions:
    """Behaviour of the service.

    Attributes
    ----------
    arm : bool
        Arm the vehicle after its first HEARTBEAT.
    lockstep : bool
        Tick once per new ODOMETRY on the vehicle's clock instead of on a timer.
    state_timeout_ticks : int
        Ticks without a new valid state before the node fails safe.
    status_rate : float
        GUIDANCE_STATUS rate [Hz, wall clock]; 0 sends none.
    heartbeat_timeout : float
        Time without the vehicle's HEARTBEAT after which it counts as lost [s].
    timing_capacity : int
        Ticks of timing figures kept in `GuidanceService.timing`.
    """

    arm: bool = True
    lockstep: bool = False
    state_timeout_ticks: int = DEFAULT_STATE_TIMEOUT_TICKS
    status_rate: float = DEFAULT_STATUS_RATE
    heartbeat_timeout: float = DEFAULT_HEARTBEAT_TIMEOUT
    timing_capacity: int = DEFAULT_TIMING_CAPACITY

    def validate(self) -> None:
        """Raise ValueError naming the first invalid option."""
        if self.state_timeout_ticks < 1:
            raise ValueError(f"state_timeout_ticks must be >= 1, got {self.state_timeout_ticks}")
        if not (math.isfinite(self.status_rate) and self.status_rate >= 0.0):
            raise ValueError(f"status_rate must be finite and >= 0 Hz, got {self.status_rate}")
        if not (math.isfinite(self.heartbeat_timeout) and self.heartbeat_timeout > 0.0):
            raise ValueError(
                f"heartbeat_timeout must be finite and > 0 s, got {self.heartbeat_timeout}"
            )


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class _Reports:
    """Counts problems per kind and logs the first of each kind."""

    def __init__(self, log: Log) -> None:
        self.counts: dict[str, int] = {}
        self._log = log

    def add(self, kind: str, detail: object) -> None:
        n = self.counts.get(kind, 0)
        self.counts[kind] = n + 1
        if n == 0:
            self._log(f"guidance: {kind}: {detail} (reported once; further ones are counted)")


class GuidanceService:
    """A guidance node served on a MAVLink link.

    Parameters
    ----------
    config : GuidanceConfig
        The guidance settings (model, gains, rate, reference, limits).
    link : LinkSettings
        Connection string and MAVLink ids; the link is opened here.
    options : ServiceOptions, optional
        Arming, lockstep, timeouts and rates.
    log : callable, optional
        Receives each report line; default: print to stderr.

    Attributes
    ----------
    node : GuidanceNode
        The socket-free logic (mode, observer, setpoint sequence, counters).
    link : pymavlink.mavutil.mavfile
        The open link.
    on_tick : list of TickHook
        ``hook(tick_output, now, timing)`` after each setpoint is sent.
    on_status : list of StatusHook
        ``hook(status)`` after each GUIDANCE_STATUS is sent.
    timing : TimingLog
        Per-tick lateness, jitter and state age.
    resends : int
        Lockstep answers sent again for a repeated state.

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
        log: Log | None = None,
    ) -> None:
        self.options = options if options is not None else ServiceOptions()
        self.options.validate()
        self.config = config
        self.settings = link
        self._log: Log = log if log is not None else _stderr
        self._reports = _Reports(self._log)
        self.node = GuidanceNode(
            config, self.options.state_timeout_ticks, wait_for_armed=self.options.arm
        )
        self.on_tick: list[TickHook] = []
        self.on_status: list[StatusHook] = []
        self.timing = TimingLog(self.options.timing_capacity)
        self.resends = 0
        self.link: Any = link.open(self.options.heartbeat_timeout)
        self.peer = peer_binding(self.link)  # None on serial and tcp links
        # Real time: the vehicle's clock (TIMESYNC), the tick's phase against the state stream,
        # and the state rate asked for with MAV_CMD_SET_MESSAGE_INTERVAL (one state per tick).
        self.clock = ClockSync()
        self.phase = PhaseLock()
        self._interval_pending = not self.options.lockstep
        self._interval_tries = 0
        self._next_interval = -math.inf
        self._closed = False
        self._target = (link.target_system, link.target_component)
        self._period = config.period  # [s]
        # Real-time schedule (monotonic clock) [s]
        self._start = math.nan
        self._k = 0  # index of the next deadline
        self._last_wake = math.nan
        # Wall-clock timers (monotonic) [s]
        self._next_heartbeat = -math.inf
        self._next_status = -math.inf
        self._next_arm = -math.inf
        self._last_vehicle_heartbeat = -math.inf
        self._arm_pending = self.options.arm
        self._arm_attempts = 0
        self._vehicle_armed_seen: bool | None = None
        # Lockstep bookkeeping
        self._vehicle_time = 0.0  # latest state time seen, vehicle clock [s]
        self._latest_time: float | None = None  # time_s of the latest accepted state [s]
        # States in a row on an older clock: how many, the latest's time, when the first came.
        self._backstep = (0, -math.inf, math.nan)
        self._latest_receipt = math.nan  # monotonic time it arrived [s]
        self._answer: Any = None  # the GUIDANCE_FORCE_SETPOINT that answered it
        self._answer_sent = -math.inf  # monotonic time the answer was (re)sent [s]
        self._empty_wakeups = 0
        self._fresh_state = False  # real time: a state arrived since the last tick

    # Public API -----------------------------------------------------------------------------

    @property
    def errors(self) -> dict[str, int]:
        """Problems counted so far, per kind (socket errors, rejected fields, hook failures)."""
        return dict(self._reports.counts)

    def run(self, stop: threading.Event, duration: float | None = None) -> None:
        """Serve until ``stop`` is set or ``duration`` [s, wall] has passed.

        Ends, however it ends, by sending one failsafe (zero-force) setpoint. The link stays
        open (see `close`).
        """
        start = time.monotonic()
        end = math.inf if duration is None else start + duration
        self._start = start
        self._k = 0
        self._last_wake = math.nan
        try:
            while not stop.is_set():
                now = time.monotonic()
                if now >= end:
                    break
                self._housekeeping(now)
                wake = min(end, now + MAX_WAIT, self._next_timer())
                if not self.options.lockstep:
                    wake = min(wake, self._deadline(self._k))
                self._wait(wake)
                if self.peer is not None and self.peer.peer is None:
                    # No peer yet: poll even when nothing is readable, so that the peer rule
                    # can close a tcpin connection that stays silent and unproven.
                    self._drain(wake)
                now = time.monotonic()
                if not self.options.lockstep and (now >= self._deadline(self._k) or self._early()):
                    self._realtime_tick(now)
        finally:
            self._stop_setpoint()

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

    # Scheduling -----------------------------------------------------------------------------

    def _deadline(self, k: int) -> float:
        return self._start + k * self._period

    def _next_timer(self) -> float:
        t = min(self._next_heartbeat, self._next_status)
        if self._arm_pending and self.node.vehicle_connected:
            t = min(t, self._next_arm)
        if self.node.vehicle_connected and not self.options.lockstep:
            t = min(t, self.clock.next_wakeup())
            if self._interval_pending:
                t = min(t, self._next_interval)
        if self.node.vehicle_connected:
            t = min(t, self._last_vehicle_heartbeat + self.options.heartbeat_timeout)
        return t

    def _wait(self, until: float) -> None:
        """Handle incoming messages until monotonic time ``until`` [s]."""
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
                if not self.options.lockstep and self._early():
                    return
            else:
                self._empty_wakeups += 1
                if self._empty_wakeups >= EMPTY_WAKEUPS_BEFORE_BACKOFF:
                    time.sleep(min(remaining, BACKOFF))

    def _drain(self, until: float = math.inf) -> int:
        """Handle pending messages, at most `MAX_DRAIN` and only until monotonic time ``until``
        (so that a flood cannot hold a tick past its deadline); return how many."""
        n = 0
        while n < MAX_DRAIN and (n == 0 or time.monotonic() < until):
            try:
                msg = self.link.recv_msg()
            except OSError as exc:
                self._reports.add("receive error", exc)
                break
            except Exception as exc:  # a parser failure must not stop control
                self._reports.add("receive failure", repr(exc))
                self.node.on_rejected()
                break
            if msg is None:
                break
            n += 1
            try:
                self._handle(msg, time.monotonic())
            except Exception as exc:  # one bad message must not stop control
                self._reports.add(f"failure handling {msg.get_type()}", repr(exc))
        if self.peer is not None and self.peer.events:
            self._on_peer_events()
        return n

    def _on_peer_events(self) -> None:
        """Log what the peer rule did: each change of peer, and the first drop of each kind."""
        assert self.peer is not None
        for event in self.peer.take_events():
            line = f"guidance: {event.describe(self.peer.rule)}"
            if event.kind == "peer":
                self._announce(dialect.MAV_SEVERITY_NOTICE, line)
            else:
                self._log(line)

    def _send(self, msg: Any, what: str) -> bool:
        try:
            self.link.mav.send(msg)
        except OSError as exc:
            self._reports.add(f"send error ({what})", exc)
            return False
        return True

    # Incoming -------------------------------------------------------------------------------

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "PEER_DROPPED":  # not from the peer: counted by the link's peer rule
            return
        if kind == "BAD_DATA":
            rejection = rejection_of(msg)
            if rejection is not None:
                self.node.on_signature_rejected()
                self._reports.add(f"signing rejected {rejection.kind.value}", rejection.detail)
                return
            self.node.on_rejected()
            self._reports.add("corrupt MAVLink data", getattr(msg, "reason", "bad frame"))
            return
        if kind.startswith("UNKNOWN_"):  # not in our dialect (e.g. an autopilot's own): counted
            self._reports.add("unknown message id ignored", kind.removeprefix("UNKNOWN_"))
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._target:
            if kind == "ODOMETRY":  # another vehicle's state, or a forger's: never used
                source = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
                self._reports.add("ODOMETRY from another system ignored", source)
            return
        if kind == "ODOMETRY":
            self._on_odometry(msg, now)
        elif kind == "HEARTBEAT":
            self._on_heartbeat(msg, now)
        elif kind == "COMMAND_ACK":
            self._on_command_ack(msg)
        elif kind == "TIMESYNC":
            self._on_timesync(msg, now)

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
        if not self.node.vehicle_connected:
            state = "armed" if armed else "disarmed"
            self._log(f"guidance: vehicle {self._target[0]}/{self._target[1]} connected ({state})")
        elif armed != self._vehicle_armed_seen:
            self._log(f"guidance: vehicle {'armed' if armed else 'disarmed'}")
        self._vehicle_armed_seen = armed
        self._last_vehicle_heartbeat = now
        self.node.on_vehicle_heartbeat(armed)
        if armed:
            self._arm_pending = False

    def _on_timesync(self, msg: Any, now: float) -> None:
        """An answer to our TIMESYNC (``tc1`` the vehicle's time), or the vehicle's own
        request (``tc1 == 0``), which we answer with our clock as the protocol asks."""
        if msg.tc1 != 0:
            self.clock.receive(msg.tc1, msg.ts1, now)
        else:
            self._send(self.link.mav.timesync_encode(round(now * 1e9), msg.ts1), "timesync")

    def _on_command_ack(self, msg: Any) -> None:
        target = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if target[0] not in (0, self.settings.own_system) or target[1] not in (
            0,
            self.settings.component_id,
        ):
            return
        if msg.command == dialect.MAV_CMD_SET_MESSAGE_INTERVAL and self._interval_pending:
            self._interval_pending = False
            if msg.result == dialect.MAV_RESULT_ACCEPTED:
                self._log(f"guidance: vehicle streams ODOMETRY at {self.config.rate:g} Hz")
            else:
                entry = dialect.enums["MAV_RESULT"].get(msg.result)
                name = entry.name if entry is not None else str(msg.result)
                self._reports.add(
                    f"state rate request {name}",
                    f"ODOMETRY at {self.config.rate:g} Hz refused; using the vehicle's own rate",
                )
            return
        if msg.command != dialect.MAV_CMD_COMPONENT_ARM_DISARM or not self._arm_pending:
            return
        if msg.result == dialect.MAV_RESULT_ACCEPTED:
            self._arm_pending = False
            self._log("guidance: arm command accepted")
            return
        entry = dialect.enums["MAV_RESULT"].get(msg.result)
        name = entry.name if entry is not None else str(msg.result)
        self._reports.add(
            f"arm command {name}", f"retrying every {ARM_RETRY_PERIOD:g} s until accepted"
        )

    def _on_odometry(self, msg: Any, now: float) -> None:
        try:
            state = decode_odometry(msg)
        except MessageRejected as exc:
            self.node.on_rejected()
            self._reports.add(f"rejected {exc.field}", exc.problem)
            return
        latest = self._latest_time
        if latest is not None and state.time_s < latest:
            # One old state is a straggler, a replay or a forgery (dropped and counted below); a
            # restarted vehicle sends nothing but states on its new clock, which never goes back,
            # and so does one whose latest state came from a forger (lockstep would stall).
            count, last, since = self._backstep
            if count == 0 or state.time_s < last:
                count, since = 0, now
            self._backstep = (count + 1, state.time_s, since)
            if count + 1 >= VEHICLE_RESTART_STATES and now - since >= VEHICLE_RESTART_CONFIRM:
                self._vehicle_restarted(state.time_s, latest)
        else:
            self._backstep = (0, -math.inf, math.nan)
        if self.options.lockstep:
            self._lockstep_state(state, now)
        elif self.node.on_state(state, now):
            self._latest_receipt = now
            self._latest_time = state.time_s
            self._fresh_state = True
            self._start += self.phase.on_arrival(now, self._start, self._period)

    def _vehicle_restarted(self, time_s: float, latest: float) -> None:
        """The vehicle's clock went back: a new vehicle process. Follow its clock and, if we
        arm, arm it again (it starts disarmed); the reference and the estimate carry on."""
        self._log(
            f"guidance: vehicle restarted (its clock went back from {latest:.2f} s to "
            f"{time_s:.2f} s); following its new clock"
            + ("; arming it again" if self.options.arm else "")
        )
        self.node.on_vehicle_restart()
        self.clock.reset()
        self._latest_time = None
        self._backstep = (0, -math.inf, math.nan)
        self._answer = None
        self._arm_pending = self.options.arm
        self._arm_attempts = 0

    # Lockstep -------------------------------------------------------------------------------

    def _lockstep_state(self, state: VesselState, now: float) -> None:
        if self._latest_time is not None and state.time_s == self._latest_time:
            # The vehicle repeats a state while it waits for our answer.
            if self._answer is None:
                self._lockstep_tick(state, now)
            elif now - self._answer_sent > LOCKSTEP_RESEND_AFTER:
                self._answer_sent = now
                self.resends += 1
                self._send(self._answer, "setpoint")
            return
        if not self.node.on_state(state, state.time_s):
            return  # older than the latest: counted as rejected by the node
        self._latest_time = state.time_s
        self._latest_receipt = now
        self._vehicle_time = state.time_s
        self._answer = None
        self._lockstep_tick(state, now)

    def _lockstep_tick(self, state: VesselState, received: float) -> None:
        prev_mode = self.node.mode
        out = self.node.tick(state.time_s)
        if out is None:
            return
        wake = time.monotonic()
        timing = TickTiming(
            wake=wake,
            deadline=received,
            lateness=wake - received,
            jitter=math.nan,
            state_age=wake - self._latest_receipt,
            missed=0,
            overruns=self.node.overruns,
            time_to_act=0.0,  # the vehicle steps on this setpoint from this state's time
        )
        self._answer = self._emit(out, state.time_s, timing, prev_mode)
        self._answer_sent = time.monotonic()

    # Real time ------------------------------------------------------------------------------

    def _early(self) -> bool:
        """Whether to tick now, before the deadline: a fresh state is in, the deadline is less
        than `EARLY_TICK_WINDOW` away, and the previous tick was at least `EARLY_TICK_SPACING`
        periods ago."""
        now = time.monotonic()
        return (
            self._fresh_state
            and self._deadline(self._k) - now <= EARLY_TICK_WINDOW
            and not now - self._last_wake < EARLY_TICK_SPACING * self._period
        )

    def _realtime_tick(self, now: float) -> None:
        self._fresh_state = False
        deadline = self._deadline(self._k)
        lateness = now - deadline
        # Index of the next deadline strictly after now; the ones between are skipped.
        k_next = max(self._k + 1, math.floor((now - self._start) / self._period) + 1)
        while self._deadline(k_next) <= now:
            k_next += 1
        missed = k_next - self._k - 1
        if missed > 0:
            self.node.on_overrun(missed)
        self._k = k_next
        jitter = now - self._last_wake - self._period
        self._last_wake = now
        prev_mode = self.node.mode
        sampled_at, act_at = self._sample_and_act_times(now)
        if math.isnan(sampled_at):
            out = self.node.tick(now)
            state_age = self.node.state_age(now)  # from receipt: the best we know unsynced
        else:
            out = self.node.tick(now, sampled_at=sampled_at, act_at=act_at)
            state_age = now - sampled_at
        if out is None:
            return
        timing = TickTiming(
            wake=now,
            deadline=deadline,
            lateness=lateness,
            jitter=jitter,
            state_age=state_age,
            missed=missed,
            overruns=self.node.overruns,
            time_to_act=act_at - now,
        )
        self._emit(out, now, timing, prev_mode)

    def _sample_and_act_times(self, now: float) -> tuple[float, float]:
        """On our clock [s]: when the latest state was sampled, and when a setpoint sent now
        will act (it acts on arrival); NaN until the clocks are synced (TIMESYNC)."""
        if self._latest_time is None or not self.clock.synced:
            return math.nan, math.nan
        return self.clock.to_local(self._latest_time), now + self.clock.one_way

    # Outgoing -------------------------------------------------------------------------------

    def _emit(
        self, out: TickOutput, now: float, timing: TickTiming, prev_mode: GuidanceMode
    ) -> Any:
        """Send a tick's setpoint, report mode changes, record timing, run hooks."""
        msg = self._encode_setpoint(out.setpoint)  # the node attaches the tick's context
        self._send(msg, "setpoint")
        mode = self.node.mode
        if mode == GuidanceMode.FAILSAFE and prev_mode != GuidanceMode.FAILSAFE:
            n = self.node.state_timeout_ticks
            self._announce(
                dialect.MAV_SEVERITY_WARNING, f"guidance: failsafe, no new state for {n} ticks"
            )
        elif mode == GuidanceMode.TRACKING and prev_mode == GuidanceMode.FAILSAFE:
            self._announce(dialect.MAV_SEVERITY_INFO, "guidance: tracking resumed")
        self.timing.record(timing)
        for hook in self.on_tick:
            try:
                hook(out, now, timing)
            except Exception as exc:  # a hook must never stop control
                self._reports.add(f"tick hook {_name(hook)} failed", repr(exc))
        return msg

    def _encode_setpoint(self, setpoint: ForceSetpoint) -> Any:
        target_system, target_component = self._target
        try:
            return encode_force_setpoint(
                self.link.mav,
                setpoint,
                target_system=target_system,
                target_component=target_component,
            )
        except MessageRejected as exc:
            # A non-finite or absurd force: command zero instead, with the same seq.
            self._reports.add("setpoint not sendable, sent failsafe instead", exc)
            safe = ForceSetpoint.zero_failsafe(setpoint.time_s, setpoint.state_time_s, setpoint.seq)
            return encode_force_setpoint(
                self.link.mav,
                safe,
                target_system=target_system,
                target_component=target_component,
            )

    def _announce(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT and log the same line."""
        self._log(text)
        raw = text.encode("ascii", "replace")[:STATUSTEXT_LENGTH]
        self._send(self.link.mav.statustext_encode(severity, raw), "statustext")

    def _node_now(self, wall: float) -> float:
        return self._vehicle_time if self.options.lockstep else wall

    def _housekeeping(self, now: float) -> None:
        """Heartbeat, vehicle timeout, arming and status, each when due (wall clock)."""
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD
            self._send_heartbeat()
        if (
            self.node.vehicle_connected
            and now - self._last_vehicle_heartbeat > self.options.heartbeat_timeout
        ):
            self.node.on_vehicle_lost()
            self._log(
                f"guidance: vehicle {self._target[0]}/{self._target[1]} lost: no HEARTBEAT "
                f"for {self.options.heartbeat_timeout:g} s"
            )
        if self._arm_pending and self.node.vehicle_connected and now >= self._next_arm:
            self._next_arm = now + ARM_RETRY_PERIOD
            self._send_arm()
        if self.node.vehicle_connected and not self.options.lockstep:
            ts1 = self.clock.poll(now)
            if ts1 is not None:
                self._send(self.link.mav.timesync_encode(0, ts1), "timesync")
            if self._interval_pending and now >= self._next_interval:
                self._request_state_rate(now)
        if self.options.status_rate > 0.0 and now >= self._next_status:
            self._next_status = now + 1.0 / self.options.status_rate
            self._send_status(self._node_now(now))

    def _send_heartbeat(self) -> None:
        mode = self.node.mode
        if mode == GuidanceMode.TRACKING:
            system_status = dialect.MAV_STATE_ACTIVE
        elif mode == GuidanceMode.FAILSAFE:
            system_status = dialect.MAV_STATE_CRITICAL
        else:
            system_status = dialect.MAV_STATE_STANDBY
        msg = self.link.mav.heartbeat_encode(
            dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0, system_status
        )
        self._send(msg, "heartbeat")

    def _request_state_rate(self, now: float) -> None:
        """Ask for ODOMETRY at the control rate (MAV_CMD_SET_MESSAGE_INTERVAL), so that one
        state comes per tick and the phase lock can put the tick just after it."""
        if self._interval_tries >= INTERVAL_TRIES:
            self._interval_pending = False
            self._reports.add(
                "state rate request unanswered",
                f"no COMMAND_ACK after {INTERVAL_TRIES} tries; using the vehicle's own rate",
            )
            return
        self._next_interval = now + INTERVAL_RETRY_PERIOD
        msg = self.link.mav.command_long_encode(
            self._target[0],
            self._target[1],
            dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
            min(self._interval_tries, 255),  # confirmation: 0 first, then retransmissions
            float(dialect.MAVLINK_MSG_ID_ODOMETRY),
            1e6 * self._period,  # param2: interval [us]
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        self._interval_tries += 1
        self._send(msg, "state rate request")

    def _send_arm(self) -> None:
        confirmation = min(self._arm_attempts, 255)  # 0 first, incremented on retransmission
        self._arm_attempts += 1
        msg = self.link.mav.command_long_encode(
            self._target[0],
            self._target[1],
            dialect.MAV_CMD_COMPONENT_ARM_DISARM,
            confirmation,
            1.0,  # param1: 1 = arm
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        self._send(msg, "arm command")

    def _send_status(self, now: float) -> None:
        status = self.node.status(now)
        sampled_at, act_at = self._sample_and_act_times(now)
        if not (self.options.lockstep or math.isnan(sampled_at)):
            status = dataclasses.replace(
                status,
                state_age=max(0.0, now - sampled_at),
                time_to_act=act_at - now,
                clock_offset=self.clock.offset,
            )
        if self.peer is not None:
            status = dataclasses.replace(
                status,
                peer=self.peer.figures()["peer"],
                peer_changes=self.peer.changes,
                peer_dropped=self.peer.dropped.total(),
            )
        try:
            msg = encode_guidance_status(self.link.mav, status)
        except MessageRejected as exc:
            self._reports.add("status not sendable", exc)
            return
        self._send(msg, "status")
        for hook in self.on_status:
            try:
                hook(status)
            except Exception as exc:  # a hook must never stop control
                self._reports.add(f"status hook {_name(hook)} failed", repr(exc))

    def _stop_setpoint(self) -> None:
        """Send one failsafe setpoint (on stop)."""
        setpoint = self.node.failsafe_setpoint(self._node_now(time.monotonic()))
        self._send(self._encode_setpoint(setpoint), "setpoint")


def _finite_or_none(value: Any) -> Any:
    """``value``, or None for a NaN or infinite float (JSON has no NaN)."""
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _name(hook: object) -> str:
    return str(getattr(hook, "__qualname__", None) or repr(hook))


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Set ``stop`` on SIGINT and SIGTERM (main thread only; handlers restored afterwards)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def main(
    config: GuidanceConfig,
    link: LinkSettings,
    options: ServiceOptions | None = None,
    *,
    stop: threading.Event | None = None,
    duration: float | None = None,
    log: Log | None = None,
    stats_path: Path | None = None,
    telemetry: SessionSettings | None = None,
    telemetry_decimation: int = 1,
    config_path: Path | None = None,
) -> int:
    """Serve ``config`` on ``link`` until SIGINT/SIGTERM, ``stop`` or ``duration`` [s].

    With ``stats_path``, the loop's timing figures and counters are written there as JSON when
    the service stops. With ``telemetry``, ticks and status are published on zenoh under
    ``vessel/<target system>/guidance/`` from a background thread (see
    :mod:`service.telemetry.publisher`); zenoh problems are reported once and never stop control.

    Returns
    -------
    int
        0 (a clean stop, after one failsafe setpoint).

    Raises
    ------
    protocol.mavlink.LinkError
        If the link cannot be opened.
    """
    out: Log = log if log is not None else _stderr
    options = options if options is not None else ServiceOptions()
    stop = stop if stop is not None else threading.Event()
    service = GuidanceService(config, link, options, log=out)
    mode = "lockstep" if options.lockstep else f"{config.rate:g} Hz"
    out(
        f"guidance: {mode} on {link.connection} as {link.own_system}/{link.component_id}; "
        f"waiting for vehicle {link.target_system}/{link.target_component}"
    )
    with contextlib.ExitStack() as stack:
        stack.enter_context(service)
        stack.enter_context(_stop_on_signals(stop))
        if telemetry is not None:
            from service.telemetry.publisher import TelemetryPublisher

            publisher = TelemetryPublisher(
                link.target_system,
                settings=telemetry,
                config=_reported_config(config, link, options, config_path),
                decimation=telemetry_decimation,
                on_problem=out,
            )
            stack.enter_context(publisher)
            service.on_tick.append(publisher.tick_hook)
            service.on_status.append(publisher.status_hook)
            out(f"guidance: telemetry on zenoh ({telemetry.describe()})")
        service.run(stop, duration)
    out(
        f"guidance: stopped (failsafe setpoint sent); {service.timing.summary()}; "
        f"overruns {service.node.overruns}; rejected {service.node.rejected}"
    )
    if stats_path is not None:
        node = service.node
        figures = {
            **service.timing.figures(),
            "overruns": node.overruns,
            "rejected": node.rejected,
            "rejected_signature": node.rejected_signature,
            "signing": signature_counts(service.link),
            "peer": None if service.peer is None else service.peer.figures(),
            "timesync": {
                k: _finite_or_none(v)
                for k, v in dataclasses.asdict(service.clock.figures()).items()
            },
            "phase_error_ms": _finite_or_none(service.phase.error * MS_PER_S),
            "failsafe_events": node.failsafe_events,
            "setpoints": node.seq,
            "resends": service.resends,
            "errors": dict(service.errors),
        }
        stats_path.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return 0


def _reported_config(
    config: GuidanceConfig, link: LinkSettings, options: ServiceOptions, path: Path | None
) -> dict[str, Any]:
    """What the ``config`` queryable answers: the guidance settings as running."""
    return {
        "config_file": None if path is None else str(path),
        "guidance": config.raw,
        "nominal_model": config.nominal.name,
        "rate_hz": config.rate,
        "rate_limits_hz": {
            "zoh": config.rate_limits.zoh,
            "one_sample_delay": config.rate_limits.one_sample_delay,
        },
        "mavlink": {
            "connection": link.connection,
            "target_system": link.target_system,
            "target_component": link.target_component,
            "system_id": link.own_system,
            "component_id": link.component_id,
            "signed": link.signing_key is not None,
        },
        "options": {
            "arm": options.arm,
            "lockstep": options.lockstep,
            "state_timeout_ticks": options.state_timeout_ticks,
            "status_rate_hz": options.status_rate,
        },
    }
