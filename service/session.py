"""The guidance session: everything the service does on a link, without the link.

:class:`GuidanceSession` is a sans-IO protocol state machine in the manner of h11: the loop
decodes what arrives into typed events and hands them to :meth:`GuidanceSession.receive`,
asks :meth:`GuidanceSession.poll` what to send now, and sleeps until
:meth:`GuidanceSession.next_wakeup`. Every time is passed in, so a test drives the session on a
fake clock, without sockets or sleeps. It wraps the tick logic (:class:`~service.node.GuidanceNode`)
and owns what lies around it:

* vehicle discovery and liveness (its HEARTBEAT; lost after ``heartbeat_timeout``);
* the mode a vehicle profile asks for (ArduPilot's MANUAL), then arming, each retried until the
  vehicle shows it;
* the state streams asked for at the control rate (MAV_CMD_SET_MESSAGE_INTERVAL, one at a time,
  since COMMAND_ACK does not say which message it answers);
* the deadline schedule (real time) or the vehicle's clock (lockstep: a tick per new state a
  period on, the answer sent again if the vehicle repeats the state);
* restart detection (:class:`RestartDetector`);
* TIMESYNC and the phase lock (:mod:`service.timesync`);
* status and heartbeat timing, mode announcements, the peer rule's reports.

Clocks
------
``now`` is always the service's monotonic clock [s]. Real time: the node clock is ``now``; tick
``k`` is due at ``start + k T``, a tick that comes more than a period late counts the deadlines it
skipped and the schedule jumps to the next future one. Lockstep: the node clock is the vehicle's
(``VesselState.time_s``); heartbeats, status and arming still run on ``now``.

Profiles
--------
What differs between vehicles is declared in :class:`VehicleTraits` (the streams that carry the
state, the mode to be in) and in the codec of the loop (which messages are state, how a force
setpoint goes on the wire). The events in and out are the seam: a new vehicle needs a codec and
traits, not a new loop.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol.types import GuidanceMode, GuidanceStatus, VesselState
from service.config.guidance import GuidanceConfig
from service.node import DEFAULT_STATE_TIMEOUT_TICKS, GuidanceNode, TickOutput
from service.reporting import Reports, milestone
from service.timesync import ClockSync, PhaseLock
from service.timing import DEFAULT_TIMING_CAPACITY, TickTiming, TimingLog

__all__ = [
    "ARM_RETRY_PERIOD",
    "DEFAULT_HEARTBEAT_TIMEOUT",
    "DEFAULT_STATUS_RATE",
    "HEARTBEAT_PERIOD",
    "LOCKSTEP_RESEND_AFTER",
    "VEHICLE_RESTART_CONFIRM",
    "VEHICLE_RESTART_STATES",
    "Actuate",
    "Announce",
    "Command",
    "CommandAck",
    "GuidanceSession",
    "Heartbeat",
    "Ignored",
    "Output",
    "PeerReport",
    "Rejected",
    "RestartDetector",
    "ServiceOptions",
    "StateReceived",
    "Status",
    "Ticked",
    "TimesyncReceived",
    "TimesyncSend",
    "VehicleHeartbeat",
    "VehicleText",
    "VehicleTraits",
]

DEFAULT_STATUS_RATE = 2.0  # [Hz] GUIDANCE_STATUS rate, wall clock
# [s] vehicle lost after this long without its HEARTBEAT (also the link's peer timeout)
DEFAULT_HEARTBEAT_TIMEOUT = 3.0
HEARTBEAT_PERIOD = 1.0  # [s] our HEARTBEAT interval (MAVLink's 1 Hz)
ARM_RETRY_PERIOD = 0.5  # [s] interval between ARM (and mode) commands until the vehicle shows it
INTERVAL_RETRY_PERIOD = 0.5  # [s] between MAV_CMD_SET_MESSAGE_INTERVAL tries until answered
INTERVAL_TRIES = 10  # [-] tries per stream before giving up (an autopilot that never answers)
LOCKSTEP_RESEND_AFTER = 0.04  # [s] wall: a repeated, answered state older than this is re-answered
# The vehicle's clock went back (it restarted, or the latest state was a forgery from the
# future) once this many states in a row are older than the latest and keep to one clock ...
VEHICLE_RESTART_STATES = 5  # [-]
VEHICLE_RESTART_CONFIRM = 0.15  # [s] wall ... for this long at least (a burst is a forgery)
# [s] a fresh state this close before the tick's deadline is used at once: the tick comes early
# rather than leave the state waiting (the deadlines keep the fixed rate) ...
EARLY_TICK_WINDOW = 1.0e-3
EARLY_TICK_SPACING = 0.5  # [periods] ... but never sooner than this after the previous tick
LOCKSTEP_PERIOD_SLACK = 0.25  # [periods] a state this much short of a period on still ticks
STATUSTEXT_LENGTH = 50  # [chars] STATUSTEXT.text size

# MAVLink numbers the session reasons about (common.xml); the codec owns the encoding.
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 4, 5, 6


# Events in ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleHeartbeat:
    """The target vehicle's HEARTBEAT: armed flag and custom mode."""

    armed: bool
    custom_mode: int = 0


@dataclass(frozen=True, slots=True)
class StateReceived:
    """A decoded, validated state of the target vehicle."""

    state: VesselState


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A COMMAND_ACK addressed to us (``result_name`` for reports)."""

    command: int
    result: int
    result_name: str = ""


@dataclass(frozen=True, slots=True)
class TimesyncReceived:
    """A TIMESYNC from the vehicle: an answer to ours (``tc1 != 0``) or its own request."""

    tc1: int
    ts1: int


@dataclass(frozen=True, slots=True)
class Rejected:
    """A message that failed decoding, validation or signing: counted as rejected."""

    kind: str
    detail: str
    signature: bool = False


@dataclass(frozen=True, slots=True)
class Ignored:
    """A message not for us (another system's state, an id outside the dialect): reported."""

    kind: str
    detail: str


@dataclass(frozen=True, slots=True)
class VehicleText:
    """A STATUSTEXT from the vehicle (an autopilot's pre-arm failure, a refusal's reason)."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class PeerReport:
    """What the link's peer rule did (`protocol.peer`): a change of peer is announced."""

    text: str
    changed: bool


Event = (
    VehicleHeartbeat
    | StateReceived
    | CommandAck
    | TimesyncReceived
    | Rejected
    | Ignored
    | VehicleText
    | PeerReport
)

# Outputs -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Actuate:
    """Send this tick's setpoint (``resend``: the same one again, for a repeated state)."""

    setpoint: object  # protocol.types.ForceSetpoint; the codec puts it on the wire
    resend: bool = False
    failsafe_stop: bool = False  # the last setpoint, on stop


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Our HEARTBEAT with this MAV_STATE."""

    system_status: int


@dataclass(frozen=True, slots=True)
class Status:
    """A GUIDANCE_STATUS to send (and hand to the status hooks)."""

    status: GuidanceStatus


@dataclass(frozen=True, slots=True)
class Announce:
    """A STATUSTEXT to the vehicle (already logged)."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class Command:
    """A COMMAND_LONG to the vehicle."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    confirmation: int = 0
    what: str = "command"


@dataclass(frozen=True, slots=True)
class TimesyncSend:
    """A TIMESYNC: our request (``tc1 == 0``) or our answer to the vehicle's."""

    tc1: int
    ts1: int


@dataclass(frozen=True, slots=True)
class Ticked:
    """A tick produced ``out`` at node time ``now`` (for the tick hooks: telemetry)."""

    out: TickOutput
    now: float
    timing: TickTiming


Output = Actuate | Heartbeat | Status | Announce | Command | TimesyncSend | Ticked


# Settings ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleTraits:
    """What a kind of vehicle needs from the session (declared by its profile).

    Attributes
    ----------
    name : str
        For reports ("our SITL vehicle", "ArduPilot Rover").
    state_streams : tuple of (int, str)
        Message ids (and names) that carry the state, asked for at the control rate in real time.
    streams_in_lockstep : bool
        The vehicle streams the state on its own clock in lockstep too (an autopilot), so the
        streams are asked for then as well; ours sends one state per tick instead.
    mode : int or None
        Custom mode the vehicle must be in before arming (ArduPilot Rover MANUAL is 0); None: any.
    mode_name : str
        Its name, for reports.
    """

    name: str = "vehicle"
    state_streams: tuple[tuple[int, str], ...] = ((331, "ODOMETRY"),)
    streams_in_lockstep: bool = False
    mode: int | None = None
    mode_name: str = ""


@dataclass(frozen=True, slots=True)
class ServiceOptions:
    """Behaviour of the service.

    Attributes
    ----------
    arm : bool
        Arm the vehicle after its first HEARTBEAT.
    lockstep : bool
        Tick on the vehicle's clock, once per new state a period on, instead of on a timer.
    state_timeout_ticks : int
        Ticks without a new valid state before the node fails safe.
    status_rate : float
        GUIDANCE_STATUS rate [Hz, wall clock]; 0 sends none.
    heartbeat_timeout : float
        Time without the vehicle's HEARTBEAT after which it counts as lost [s].
    timing_capacity : int
        Ticks of timing figures kept.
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


@dataclass(slots=True)
class RestartDetector:
    """Tells a restarted vehicle from a straggler, a replay or a forged state from the future.

    One old state is dropped. A restarted vehicle sends nothing but states on its new clock,
    which never goes back, and so does one whose latest state came from a forger (which would
    otherwise stall lockstep): `VEHICLE_RESTART_STATES` states in a row older than the latest,
    each newer than the one before, over `VEHICLE_RESTART_CONFIRM` of wall time at least.
    """

    count: int = 0  # states in a row on the older clock
    last: float = -math.inf  # the latest of them, vehicle clock [s]
    since: float = math.nan  # when the first of them came, wall [s]

    def observe(self, time_s: float, latest: float | None, now: float) -> bool:
        """A state at vehicle time ``time_s`` arrived at ``now``; True once it is a restart."""
        if latest is None or time_s >= latest:
            self.reset()
            return False
        if self.count == 0 or time_s < self.last:
            self.count, self.since = 0, now
        self.count += 1
        self.last = time_s
        return self.count >= VEHICLE_RESTART_STATES and now - self.since >= VEHICLE_RESTART_CONFIRM

    def reset(self) -> None:
        """Back to no streak."""
        self.count, self.last, self.since = 0, -math.inf, math.nan


@dataclass(slots=True)
class _Retry:
    """A request repeated every ``period`` until ``done`` (arming, the mode)."""

    period: float
    pending: bool = False
    attempts: int = 0
    next_at: float = -math.inf

    def due(self, now: float) -> bool:
        return self.pending and now >= self.next_at

    def sent(self, now: float) -> int:
        """Record a try at ``now``; return its confirmation number (0 first, then 1, 2, ...)."""
        self.next_at = now + self.period
        self.attempts += 1
        return min(self.attempts - 1, 255)

    def restart(self, pending: bool) -> None:
        self.pending, self.attempts, self.next_at = pending, 0, -math.inf


@dataclass(slots=True)
class _StreamRequests:
    """The state streams still to be asked for, head first, with the head's tries."""

    queue: list[tuple[int, str]] = field(default_factory=list)
    tries: int = 0
    next_at: float = -math.inf


# The session -------------------------------------------------------------------------------


class GuidanceSession:
    """The service's side of the link, sans IO (module notes).

    Parameters
    ----------
    config : GuidanceConfig
        The guidance settings (model, gains, rate, reference, limits).
    options : ServiceOptions, optional
        Arming, lockstep, timeouts and rates.
    traits : VehicleTraits, optional
        What the vehicle's profile needs (state streams, mode); default our SITL vehicle.
    target : (int, int)
        The vehicle's system and component ids (for reports).
    logger : logging.Logger, optional
        Where reports go; default ``logging.getLogger("guidance")``.

    Attributes
    ----------
    node : GuidanceNode
        The tick logic (mode, observer, setpoint sequence, counters).
    clock : ClockSync
        The vehicle's clock (TIMESYNC).
    phase : PhaseLock
        The tick schedule's phase against the state stream.
    timing : TimingLog
        Per-tick lateness, jitter and state age.
    reports : Reports
        Problems counted per kind.
    resends : int
        Lockstep answers sent again for a repeated state.
    """

    def __init__(
        self,
        config: GuidanceConfig,
        options: ServiceOptions | None = None,
        traits: VehicleTraits | None = None,
        *,
        target: tuple[int, int] = (1, 1),
        logger: logging.Logger | None = None,
    ) -> None:
        self.options = options if options is not None else ServiceOptions()
        self.options.validate()
        self.config = config
        self.traits = traits if traits is not None else VehicleTraits()
        self.target = target
        self.log = logger if logger is not None else logging.getLogger("guidance")
        self.reports = Reports(self.log)
        self.node = GuidanceNode(
            config, self.options.state_timeout_ticks, wait_for_armed=self.options.arm
        )
        self.timing = TimingLog(self.options.timing_capacity)
        self.clock = ClockSync()
        self._clock_keeps_time = True  # as last announced (`_watch_clock`)
        self.phase = PhaseLock()
        self.restart = RestartDetector()
        self.resends = 0
        # The link's peer rule, for status: () -> (peer address or None, changes, drops); set
        # by the loop where the link has one (udp and tcpin links).
        self.peer_info: Callable[[], tuple[str | None, int, int]] | None = None
        self._period = config.period  # [s]
        self._lockstep = self.options.lockstep
        self._outbox: list[Output] = []
        # Real-time schedule [s]: tick k is due at start + k T
        self._start = math.nan
        self._k = 0
        self._last_wake = math.nan
        self._fresh_state = False  # a state arrived since the last tick
        # Timers [s, wall]
        self._next_heartbeat = -math.inf
        self._next_status = -math.inf
        self._last_vehicle_heartbeat = -math.inf
        self._arm = _Retry(ARM_RETRY_PERIOD, pending=self.options.arm)
        self._mode = _Retry(ARM_RETRY_PERIOD, pending=self.traits.mode is not None)
        streams = not self._lockstep or self.traits.streams_in_lockstep
        self._streams = _StreamRequests(list(self.traits.state_streams) if streams else [])
        self._vehicle_armed_seen: bool | None = None
        self._vehicle_mode: int | None = None
        self._last_text = ""  # the vehicle's latest STATUSTEXT (a refusal's reason)
        # The latest accepted state and its answer
        self._latest_time: float | None = None  # vehicle clock [s]
        self._latest_receipt = math.nan  # wall [s]
        self._vehicle_time = 0.0  # lockstep node clock [s]
        self._ticked_time = -math.inf  # lockstep: vehicle time of the latest tick [s]
        self.answer: object | None = None  # the setpoint that answered the latest state
        self._answer_sent = -math.inf  # wall [s]

    # Public API -----------------------------------------------------------------------------

    def start(self, now: float) -> None:
        """Start the tick schedule at ``now`` (real time: tick 0 is due then)."""
        self._start = now
        self._k = 0
        self._last_wake = math.nan

    @property
    def errors(self) -> dict[str, int]:
        """Problems counted so far, per kind."""
        return dict(self.reports.counts)

    def receive(self, event: Event, now: float) -> None:
        """Handle one event that arrived at ``now`` [s, wall]."""
        if isinstance(event, StateReceived):
            self._on_state(event.state, now)
        elif isinstance(event, VehicleHeartbeat):
            self._on_heartbeat(event, now)
        elif isinstance(event, CommandAck):
            self._on_ack(event)
        elif isinstance(event, TimesyncReceived):
            if event.tc1 != 0:
                jumps = self.clock.jumps
                self.clock.receive(event.tc1, event.ts1, now)
                self._watch_clock(jumps)
            else:  # the vehicle's own request: answer with our clock, as the protocol asks
                self._outbox.append(TimesyncSend(round(now * 1e9), event.ts1))
        elif isinstance(event, Rejected):
            if event.signature:
                self.node.on_signature_rejected()
            else:
                self.node.on_rejected()
            self.reports.add(event.kind, event.detail)
        elif isinstance(event, Ignored):
            self.reports.add(event.kind, event.detail)
        elif isinstance(event, VehicleText):
            self._last_text = event.text
            if event.severity <= SEVERITY_WARNING:
                self.reports.add(f"vehicle says {event.text}", f"severity {event.severity}")
        elif isinstance(event, PeerReport):
            if event.changed:
                self._announce(SEVERITY_NOTICE, event.text, "peer")
            else:
                self.log.info("%s", event.text)

    def poll(self, now: float) -> list[Output]:
        """Run what is due at ``now`` [s, wall]; return what to send, in order."""
        self._housekeeping(now)
        ticking = not self._lockstep and not math.isnan(self._start)
        if ticking and (now >= self._deadline(self._k) or self._early(now)):
            self._realtime_tick(now)
        out, self._outbox = self._outbox, []
        return out

    def next_wakeup(self) -> float:
        """When :meth:`poll` next has something to do [s, wall] (sooner if an event comes)."""
        t = self._next_heartbeat
        if self.options.status_rate > 0.0:
            t = min(t, self._next_status)
        connected = self.node.vehicle_connected
        if connected:
            t = min(t, self._last_vehicle_heartbeat + self.options.heartbeat_timeout)
            if self._mode.pending:
                t = min(t, self._mode.next_at)
            elif self._arm.pending:
                t = min(t, self._arm.next_at)
            if not self._lockstep:
                t = min(t, self.clock.next_wakeup())
            if self._streams.queue:
                t = min(t, self._streams.next_at)
        if not self._lockstep and not math.isnan(self._start):
            t = min(t, self._deadline(self._k))
        return t

    def early_tick_due(self, now: float) -> bool:
        """Whether a fresh state makes the tick due before its deadline (the loop stops waiting)."""
        return not self._lockstep and self._early(now)

    def stop(self, now: float) -> list[Output]:
        """The last outputs: one failsafe (zero-force) setpoint."""
        setpoint = self.node.failsafe_setpoint(self._node_now(now))
        return [*self._outbox, Actuate(setpoint, failsafe_stop=True)]

    def status(self, now: float) -> GuidanceStatus:
        """The GUIDANCE_STATUS as of ``now`` [s, wall]."""
        status = self.node.status(self._node_now(now))
        sampled_at, act_at = self._sample_and_act_times(now)
        if not (self._lockstep or math.isnan(sampled_at)):
            status = dataclasses.replace(
                status,
                state_age=max(0.0, now - sampled_at),
                time_to_act=act_at - now,
                clock_offset=self.clock.offset,
            )
        if self.peer_info is not None:
            peer, changes, dropped = self.peer_info()
            status = dataclasses.replace(
                status, peer=peer, peer_changes=changes, peer_dropped=dropped
            )
        return status

    # Incoming -------------------------------------------------------------------------------

    def _on_heartbeat(self, hb: VehicleHeartbeat, now: float) -> None:
        armed = hb.armed
        if not self.node.vehicle_connected:
            state = "armed" if armed else "disarmed"
            self.log.info(
                "vehicle %d/%d connected (%s)",
                self.target[0],
                self.target[1],
                state,
                extra=milestone("vehicle_connected", armed=armed),
            )
        elif armed != self._vehicle_armed_seen:
            state = "armed" if armed else "disarmed"
            self.log.info("vehicle %s", state, extra=milestone(f"vehicle_{state}"))
        self._vehicle_armed_seen = armed
        self._last_vehicle_heartbeat = now
        self.node.on_vehicle_heartbeat(armed)
        if self.traits.mode is not None:
            if hb.custom_mode == self.traits.mode and self._vehicle_mode != hb.custom_mode:
                self.log.info(
                    "vehicle in %s",
                    self.traits.mode_name or f"mode {hb.custom_mode}",
                    extra=milestone("vehicle_in_mode"),
                )
            self._vehicle_mode = hb.custom_mode
            self._mode.pending = hb.custom_mode != self.traits.mode
        if armed:
            self._arm.pending = False

    def _on_ack(self, ack: CommandAck) -> None:
        name = ack.result_name or str(ack.result)
        if ack.command == MAV_CMD_SET_MESSAGE_INTERVAL and self._streams.queue:
            if ack.result == MAV_RESULT_IN_PROGRESS:
                return
            _, stream = self._streams.queue.pop(0)
            self._streams.tries, self._streams.next_at = 0, -math.inf
            if ack.result == MAV_RESULT_ACCEPTED:
                self.log.info("vehicle streams %s at %g Hz", stream, self.config.rate)
            else:
                reason = f" ({self._last_text})" if self._last_text else ""
                self.reports.add(
                    f"state rate request {name}",
                    f"{stream} at {self.config.rate:g} Hz refused{reason}; using the vehicle's "
                    "own rate",
                )
            return
        if ack.command == MAV_CMD_DO_SET_MODE and self._mode.pending:
            if ack.result != MAV_RESULT_ACCEPTED:
                reason = f" ({self._last_text})" if self._last_text else ""
                self.reports.add(
                    f"mode command {name}",
                    f"{self.traits.mode_name} refused{reason}; retrying every "
                    f"{ARM_RETRY_PERIOD:g} s",
                )
            return
        if ack.command != MAV_CMD_COMPONENT_ARM_DISARM or not self._arm.pending:
            return
        if ack.result == MAV_RESULT_ACCEPTED:
            self._arm.pending = False
            self.log.info("arm command accepted")
            return
        reason = f" ({self._last_text})" if self._last_text else ""
        self.reports.add(
            f"arm command {name}", f"refused{reason}; retrying every {ARM_RETRY_PERIOD:g} s"
        )

    def _on_state(self, state: VesselState, now: float) -> None:
        latest = self._latest_time
        if self.restart.observe(state.time_s, latest, now):
            assert latest is not None
            self._vehicle_restarted(state.time_s, latest)
        if self._lockstep:
            self._lockstep_state(state, now)
        elif self.node.on_state(state, now):
            self._latest_receipt = now
            self._latest_time = state.time_s
            self._fresh_state = True
            jumps = self.clock.jumps
            self.clock.check_state(state.time_s, now)
            self._watch_clock(jumps)
            if not math.isnan(self._start):
                self._start += self.phase.on_arrival(now, self._start, self._period)

    def _vehicle_restarted(self, time_s: float, latest: float) -> None:
        """The vehicle's clock went back: a new vehicle process. Follow its clock and, if we
        arm, arm it again (it starts disarmed); the reference and the estimate carry on."""
        self.log.warning(
            "vehicle restarted (its clock went back from %.2f s to %.2f s); following its new "
            "clock%s",
            latest,
            time_s,
            "; arming it again" if self.options.arm else "",
            extra=milestone("vehicle_restarted"),
        )
        self.node.on_vehicle_restart()
        self.clock.reset()
        self._latest_time = None
        self._ticked_time = -math.inf
        self.restart.reset()
        self.answer = None
        self._arm.restart(self.options.arm)
        self._mode.restart(self.traits.mode is not None)

    # Lockstep -------------------------------------------------------------------------------

    def _lockstep_state(self, state: VesselState, now: float) -> None:
        if self._latest_time is not None and state.time_s == self._latest_time:
            # The vehicle repeats a state while it waits for our answer.
            if self.answer is None:
                self._lockstep_tick(state, now)
            elif now - self._answer_sent > LOCKSTEP_RESEND_AFTER:
                self._answer_sent = now
                self.resends += 1
                self._outbox.append(Actuate(self.answer, resend=True))
            return
        if not self.node.on_state(state, state.time_s):
            return  # older than the latest: counted as rejected by the node
        self._latest_time = state.time_s
        self._latest_receipt = now
        self._vehicle_time = state.time_s
        self.answer = None
        # A vehicle that streams faster than the control rate (an autopilot) is ticked once a
        # period on its clock; ours sends one state a period, each ticked.
        if state.time_s - self._ticked_time >= (1.0 - LOCKSTEP_PERIOD_SLACK) * self._period:
            self._lockstep_tick(state, now)

    def _lockstep_tick(self, state: VesselState, received: float) -> None:
        prev_mode = self.node.mode
        out = self.node.tick(state.time_s)
        if out is None:
            return
        self._ticked_time = state.time_s
        timing = TickTiming(
            wake=received,
            deadline=received,
            lateness=0.0,
            jitter=math.nan,
            state_age=received - self._latest_receipt,
            missed=0,
            overruns=self.node.overruns,
            time_to_act=0.0,  # the vehicle steps on this setpoint from this state's time
        )
        self.answer = out.setpoint
        self._answer_sent = received
        self._emit(out, state.time_s, timing, prev_mode)

    # Real time ------------------------------------------------------------------------------

    def _deadline(self, k: int) -> float:
        return self._start + k * self._period

    def _early(self, now: float) -> bool:
        """A fresh state is in, the deadline is less than `EARLY_TICK_WINDOW` away, and the
        previous tick was at least `EARLY_TICK_SPACING` periods ago."""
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

    def _watch_clock(self, jumps: int) -> None:
        """Report a jump of the vehicle's clock (``jumps`` were counted before), and say once
        when it stops or starts keeping ours again."""
        if self.clock.jumps > jumps:
            self.reports.add(
                "the vehicle's clock jumped",
                "its time no longer fits the TIMESYNC estimate; the sync restarts and the law "
                "uses states as received until it has resynced",
            )
        keeps = self.clock.keeps_time
        if keeps == self._clock_keeps_time:
            return
        self._clock_keeps_time = keeps
        skew = 100.0 * self.clock.skew
        if keeps:
            self.log.info(
                "the vehicle's clock keeps ours again (rate %+.2f %%): predicting from its "
                "sample times", skew, extra=milestone("clock_keeps_time"),
            )  # fmt: skip
        else:
            self.log.warning(
                "the vehicle's clock runs %+.1f %% off ours: the law uses each state as "
                "received, without prediction, until it keeps time",
                skew,
                extra=milestone("clock_not_keeping_time"),
            )

    def _sample_and_act_times(self, now: float) -> tuple[float, float]:
        """On our clock [s]: when the latest state was sampled, and when a setpoint sent now
        will act (it acts on arrival); NaN until the clocks are synced (TIMESYNC), and while
        the vehicle's clock does not keep ours."""
        if self._latest_time is None or not self.clock.synced or not self.clock.keeps_time:
            return math.nan, math.nan
        return self.clock.to_local(self._latest_time), now + self.clock.one_way

    # Outgoing -------------------------------------------------------------------------------

    def _emit(self, out: TickOutput, now: float, timing: TickTiming, prev: GuidanceMode) -> None:
        """Queue a tick's setpoint, announce mode changes, record timing."""
        self._outbox.append(Actuate(out.setpoint))
        mode = self.node.mode
        if mode == GuidanceMode.FAILSAFE and prev != GuidanceMode.FAILSAFE:
            n = self.node.state_timeout_ticks
            self._announce(SEVERITY_WARNING, f"failsafe, no new state for {n} ticks", "failsafe")
        elif mode == GuidanceMode.TRACKING and prev == GuidanceMode.FAILSAFE:
            self._announce(SEVERITY_INFO, "tracking resumed", "tracking_resumed")
        self.timing.record(timing)
        self._outbox.append(Ticked(out, now, timing))

    def _announce(self, severity: int, text: str, event: str) -> None:
        """Log a line (milestone ``event``) and say it to the vehicle in a STATUSTEXT."""
        level = logging.WARNING if severity <= SEVERITY_WARNING else logging.INFO
        self.log.log(level, "%s", text, extra=milestone(event))
        self._outbox.append(Announce(severity, f"guidance: {text}"[:STATUSTEXT_LENGTH]))

    def _node_now(self, wall: float) -> float:
        return self._vehicle_time if self._lockstep else wall

    def _housekeeping(self, now: float) -> None:
        """Heartbeat, vehicle timeout, mode, arming, clock and status, each when due."""
        box = self._outbox
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD
            box.append(Heartbeat(self._system_status()))
        connected = self.node.vehicle_connected
        if connected and now - self._last_vehicle_heartbeat >= self.options.heartbeat_timeout:
            self.node.on_vehicle_lost()
            connected = False
            self.log.warning(
                "vehicle %d/%d lost: no HEARTBEAT for %g s",
                self.target[0],
                self.target[1],
                self.options.heartbeat_timeout,
                extra=milestone("vehicle_lost"),
            )
        if connected:
            if self._mode.due(now) and self.traits.mode is not None:
                confirmation = self._mode.sent(now)
                params = (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.traits.mode))
                box.append(
                    Command(MAV_CMD_DO_SET_MODE, (*params, 0.0, 0.0, 0.0, 0.0, 0.0), confirmation)
                )
            elif not self._mode.pending and self._arm.due(now):
                confirmation = self._arm.sent(now)
                box.append(
                    Command(
                        MAV_CMD_COMPONENT_ARM_DISARM,
                        (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),  # param1: 1 = arm
                        confirmation,
                        "arm command",
                    )
                )
            if not self._lockstep:
                ts1 = self.clock.poll(now)
                if ts1 is not None:
                    box.append(TimesyncSend(0, ts1))
            if self._streams.queue and now >= self._streams.next_at:
                self._request_stream(now)
        if self.options.status_rate > 0.0 and now >= self._next_status:
            self._next_status = now + 1.0 / self.options.status_rate
            box.append(Status(self.status(now)))

    def _system_status(self) -> int:
        mode = self.node.mode
        if mode == GuidanceMode.TRACKING:
            return MAV_STATE_ACTIVE
        if mode == GuidanceMode.FAILSAFE:
            return MAV_STATE_CRITICAL
        return MAV_STATE_STANDBY

    def _request_stream(self, now: float) -> None:
        """Ask for the head state stream at the control rate, so that one state comes per tick
        and the phase lock can put the tick just after it."""
        streams = self._streams
        msg_id, name = streams.queue[0]
        if streams.tries >= INTERVAL_TRIES:
            streams.queue.pop(0)
            streams.tries, streams.next_at = 0, -math.inf
            self.reports.add(
                "state rate request unanswered",
                f"no COMMAND_ACK for {name} after {INTERVAL_TRIES} tries; using the vehicle's "
                "own rate",
            )
            return
        streams.next_at = now + INTERVAL_RETRY_PERIOD
        params = (float(msg_id), 1e6 * self._period, 0.0, 0.0, 0.0, 0.0, 0.0)  # [us] interval
        self._outbox.append(
            Command(
                MAV_CMD_SET_MESSAGE_INTERVAL,
                params,
                min(streams.tries, 255),  # confirmation: 0 first, then retransmissions
                "state rate request",
            )
        )
        streams.tries += 1
