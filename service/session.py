"""The guidance session: everything the service does on a link, without the link.

:class:`GuidanceSession` is a sans-IO protocol state machine in the manner of h11: the loop
decodes what arrives into typed events (:mod:`service.events`) and hands them to
:meth:`GuidanceSession.receive`, asks :meth:`GuidanceSession.poll` what to send now, and sleeps
until :meth:`GuidanceSession.next_wakeup`. Every time is passed in, so a test drives the session
on a fake clock, without sockets or sleeps.

The session alone decides. Its phase (:class:`~service.phases.Phase`: no vehicle, configuring,
tracking, failsafe, vehicle lost) changes only by a row of :data:`~service.phases.TRANSITIONS`,
whose effects it carries out; what a tick sends follows from the phase. Around that:

* the schedule (:mod:`service.schedule`): its own deadlines in real time, the vehicle's clock in
  lockstep, behind one interface;
* the control maths (:class:`~service.node.GuidanceNode`: law, observer, prediction, the forces
  sent, and the vehicle's model of what it applies);
* the duties besides the tick (:mod:`service.upkeep`): HEARTBEAT and status, the vehicle's mode,
  arming, state streams and frame origin, each retried until it shows;
* the vehicle's clock (:mod:`service.timesync`) and restart detection (`RestartDetector`).

Clocks
------
``now`` is always the service's monotonic clock [s]. The node clock is ``now`` in real time and
the vehicle's (``VesselState.time_s``) in lockstep; heartbeats, status and arming run on ``now``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from protocol.constants import MavState, Severity
from protocol.types import GuidanceStatus, GuidanceStatusFlags, VesselState
from service.config.guidance import GuidanceConfig
from service.core.actuation import Actuation
from service.core.geodesy import ne_offset
from service.events import (
    Actuate,
    Announce,
    CommandAck,
    Event,
    Ignored,
    OriginReceived,
    Output,
    PeerReport,
    Rejected,
    StateReceived,
    Status,
    Ticked,
    TimesyncReceived,
    TimesyncSend,
    VehicleHeartbeat,
    VehicleText,
)
from service.node import GuidanceNode, TickOutput
from service.options import ServiceOptions, VehicleTraits
from service.phases import TICK_SENDS, TRANSITIONS, Effect, Phase, Sends, Trigger, tick_trigger
from service.reporting import Reports, milestone
from service.schedule import LockstepSchedule, RealtimeSchedule, Resend, Schedule, TickDue
from service.timesync import ClockSync, PhaseLock
from service.timing import TickTiming, TimingLog
from service.upkeep import Beacon, ClockWatch, Configurator

__all__ = ["SCALED", "Counters", "GuidanceSession", "RestartDetector"]

# The vehicle's clock went back (it restarted, or the latest state was a forgery from the
# future) once this many states in a row are older than the latest and keep to one clock ...
VEHICLE_RESTART_STATES = 5  # [-]
VEHICLE_RESTART_CONFIRM = 0.15  # [s] wall ... for this long at least (a burst is a forgery)
STATUSTEXT_LENGTH = 50  # [chars] STATUSTEXT.text size
SCALED = "force beyond what the vehicle applies"  # the report's kind
CONNECTED = frozenset((Phase.CONFIGURING, Phase.TRACKING, Phase.FAILSAFE))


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
class Counters:
    """What the session counted since it started."""

    ticks: int = 0  # ticks that sent a setpoint
    overruns: int = 0  # deadlines missed (real time)
    rejected: int = 0  # messages refused (decoding, validation, signing, older states)
    rejected_signature: int = 0  # of those, by MAVLink 2 signing
    failsafe_events: int = 0  # times tracking fell into failsafe
    resends: int = 0  # lockstep answers sent again for a repeated state


class GuidanceSession:
    """The service's side of the link, sans IO (module notes).

    Parameters
    ----------
    config : GuidanceConfig
        The guidance settings (model, gains, rate, reference, limits, origin).
    options : ServiceOptions, optional
        Arming, lockstep, timeouts and rates.
    traits : VehicleTraits, optional
        What the vehicle's profile needs (state streams, mode, frame origin); default ours.
    target : (int, int)
        The vehicle's system and component ids (for reports).
    logger : logging.Logger, optional
        Where reports go; default ``logging.getLogger("guidance")``.
    actuation : Actuation, optional
        The vehicle's model of what it applies (the profile's); default all it is sent.
    """

    def __init__(
        self,
        config: GuidanceConfig,
        options: ServiceOptions | None = None,
        traits: VehicleTraits | None = None,
        *,
        target: tuple[int, int] = (1, 1),
        logger: logging.Logger | None = None,
        actuation: Actuation | None = None,
    ) -> None:
        self.options = options if options is not None else ServiceOptions()
        self.options.validate()
        self.config, self.target = config, target
        self.traits = traits if traits is not None else VehicleTraits()
        self.log = logger if logger is not None else logging.getLogger("guidance")
        self.reports = Reports(self.log)
        self.phase = Phase.NO_VEHICLE
        self.counters = Counters()
        self.node = GuidanceNode(config, actuation=actuation)
        self.timing = TimingLog(self.options.timing_capacity)
        self.clock, self.phase_lock, self.restart = ClockSync(), PhaseLock(), RestartDetector()
        self.schedule: Schedule = (
            LockstepSchedule(config.period)
            if self.options.lockstep
            else RealtimeSchedule(config.period, self.phase_lock)
        )
        self.beacon = Beacon(self.options.status_rate)
        origin = self.traits.needs_origin and config.origin is not None
        self.configurator = Configurator(
            self.options,
            self.traits,
            config.period,
            origin_wanted=origin,
            log=self.log,
            reports=self.reports,
        )
        self.clock_watch = ClockWatch(self.clock, self.log, self.reports)
        # The link's peer rule, for status: () -> (peer address or None, changes, drops); set
        # by the loop where the link has one (udp and tcpin links).
        self.peer_info: Callable[[], tuple[str | None, int, int]] | None = None
        self.vehicle_armed = False
        self.offset: tuple[float, float] | None = None if origin else (0.0, 0.0)  # [m] N, E
        if self.traits.needs_origin and config.origin is None:
            self.log.warning(
                "no simulation.origin in the guidance file: the reference is taken "
                "in the EKF's frame (its origin is where the boat was at its first "
                "GPS fix)"
            )
        self._last_heartbeat = -math.inf  # [s, wall]
        self._state: VesselState | None = None  # the latest accepted state
        self._received = math.nan  # [s, wall] when it came
        self._used_time = -math.inf  # [s, vehicle] the latest state a tracking tick used
        self._without_state = 0  # ticks in a row without a fresh state
        self._restarted_from = (math.nan, math.nan)  # [s] vehicle clock before, after
        self._start_at = math.nan  # [s, node clock] where a starting reference starts
        self._outbox: list[Output] = []
        self._handlers: dict[type, Callable[[Any, float], None]] = {
            VehicleHeartbeat: self._on_heartbeat,
            StateReceived: self._on_state,
            OriginReceived: self._on_origin,
            CommandAck: self._on_ack,
            TimesyncReceived: self._on_timesync,
            Rejected: self._on_rejected,
            Ignored: self._on_ignored,
            VehicleText: self._on_text,
            PeerReport: self._on_peer,
        }
        self._effects: dict[Effect, Callable[[], None]] = {
            Effect.CONNECTED: self._connected,
            Effect.CONFIGURE: self._configure,
            Effect.TRACK: self._track,
            Effect.FAILSAFE: self._failsafe,
            Effect.RESUME: self._resume,
            Effect.LOST: self._lost,
            Effect.RESTART: self._restart,
        }

    # Public API -----------------------------------------------------------------------------

    @property
    def errors(self) -> dict[str, int]:
        """Problems counted so far, per kind."""
        return dict(self.reports.counts)

    def start(self, now: float) -> None:
        """Start the tick schedule at ``now`` (real time: tick 0 is due then)."""
        self.schedule.start(now)

    def receive(self, event: Event, now: float) -> None:
        """Handle one event that arrived at ``now`` [s, wall]."""
        self._handlers[type(event)](event, now)

    def poll(self, now: float) -> list[Output]:
        """Run what is due at ``now`` [s, wall]; return what to send, in order."""
        if self.phase in CONNECTED and now - self._last_heartbeat >= self.options.heartbeat_timeout:
            self._fire(Trigger.SILENT)
        status = Status(self.status(now)) if self.beacon.status_due(now) else None
        self._outbox += self.beacon.poll(now, self._system_status(), status)
        if self.phase in CONNECTED:
            self._outbox += self.configurator.poll(now)
            ts1 = self.clock.poll(now) if self.schedule.realtime else None
            if ts1 is not None:
                self._outbox.append(TimesyncSend(0, ts1))
        due = self.schedule.poll(now)
        if due is not None:
            self._tick(due)
        out, self._outbox = self._outbox, []
        return out

    def next_wakeup(self) -> float:
        """When :meth:`poll` next has something to do [s, wall] (sooner if an event comes)."""
        t = min(self.beacon.next_wakeup(), self.schedule.next_wakeup())
        if self.phase in CONNECTED:
            t = min(
                t,
                self._last_heartbeat + self.options.heartbeat_timeout,
                self.configurator.next_wakeup(),
            )
            if self.schedule.realtime:
                t = min(t, self.clock.next_wakeup())
        return t

    def early_tick_due(self, now: float) -> bool:
        """Whether a fresh state makes the tick due before its deadline (the loop stops waiting)."""
        return self.schedule.early_tick_due(now)

    def stop(self, now: float) -> list[Output]:
        """The last outputs: one failsafe (zero-force) setpoint."""
        state_time = self._state.time_s if self._state is not None else 0.0
        setpoint = self.node.failsafe_setpoint(self.schedule.node_now(now), state_time)
        return [*self._outbox, Actuate(setpoint, failsafe_stop=True)]

    def status(self, now: float) -> GuidanceStatus:
        """The GUIDANCE_STATUS as of ``now`` [s, wall]."""
        flags = GuidanceStatusFlags(0)
        for on, flag in (
            (self.vehicle_armed, GuidanceStatusFlags.ARMED),
            (self.phase in CONNECTED, GuidanceStatusFlags.VEHICLE_CONNECTED),
            (self.phase is Phase.TRACKING, GuidanceStatusFlags.STATE_VALID),
            (self.node.saturated, GuidanceStatusFlags.SATURATED),
        ):
            if on:
                flags |= flag
        age, to_act = self._age_and_time_to_act(now)
        peer, changes, dropped = self.peer_info() if self.peer_info is not None else (None, 0, 0)
        (ex, ey, epsi), (bx, by, bz), c = self.node.eta_e, self.node.b_hat, self.counters
        offset = self.clock.offset if self.schedule.realtime else math.nan
        return GuidanceStatus(
            time_s=self.schedule.node_now(now),
            mode=self.phase.mode,
            flags=flags,
            err_x=ex,
            err_y=ey,
            err_psi=epsi,
            bhat_surge=bx,
            bhat_sway=by,
            bhat_yaw=bz,
            overruns=c.overruns,
            state_age=age,
            ticks=c.ticks,
            rejected=c.rejected,
            rejected_signature=c.rejected_signature,
            time_to_act=to_act,
            clock_offset=offset,
            peer=peer,
            peer_changes=changes,
            peer_dropped=dropped,
        )

    # Transitions ----------------------------------------------------------------------------

    def _fire(self, trigger: Trigger) -> None:
        """Move by the table's row for (phase, trigger), carrying out its effects; none: stay."""
        transition = TRANSITIONS.get((self.phase, trigger))
        if transition is None:
            return
        self.phase = transition.target
        for effect in transition.effects:
            self._effects[effect]()

    def _connected(self) -> None:
        armed = self.vehicle_armed
        self.log.info(
            "vehicle %d/%d connected (%s)",
            *self.target,
            "armed" if armed else "disarmed",
            extra=milestone("vehicle_connected", armed=armed),
        )

    def _configure(self) -> None:
        self.configurator.begin(streams=True)

    def _track(self) -> None:
        if self.node.started:
            self.node.resume()
            self._announce(Severity.INFO, "tracking resumed", "tracking_resumed")
        else:
            self.node.start(self._start_at)
            self.log.info("tracking: the reference starts", extra=milestone("tracking"))

    def _failsafe(self) -> None:
        self.counters.failsafe_events += 1
        n = self.options.state_timeout_ticks
        self._announce(Severity.WARNING, f"failsafe, no new state for {n} ticks", "failsafe")

    def _resume(self) -> None:
        self.node.resume()
        self._announce(Severity.INFO, "tracking resumed", "tracking_resumed")

    def _lost(self) -> None:
        self.log.warning(
            "vehicle %d/%d lost: no HEARTBEAT for %g s",
            *self.target,
            self.options.heartbeat_timeout,
            extra=milestone("vehicle_lost"),
        )

    def _restart(self) -> None:
        """The vehicle's clock went back: a new vehicle process. Follow its clock and, if we
        arm, arm it again (it starts disarmed); the reference and the estimate carry on."""
        latest, time_s = self._restarted_from
        self.log.warning(
            "vehicle restarted (its clock went back from %.2f s to %.2f s); "
            "following its new clock%s",
            latest,
            time_s,
            "; arming it again" if self.options.arm else "",
            extra=milestone("vehicle_restarted"),
        )
        self.node.forget_vehicle()
        self.clock.reset()
        self.restart.reset()
        self.schedule.restart()
        self._state, self._used_time = None, -math.inf
        self.configurator.begin(streams=True)

    # Incoming -------------------------------------------------------------------------------

    def _on_heartbeat(self, hb: VehicleHeartbeat, now: float) -> None:
        self.configurator.on_heartbeat(hb.armed, hb.custom_mode)
        self._last_heartbeat = now
        was = self.vehicle_armed
        self.vehicle_armed = hb.armed
        if self.phase in CONNECTED:
            if hb.armed != was:
                state = "armed" if hb.armed else "disarmed"
                self.log.info("vehicle %s", state, extra=milestone(f"vehicle_{state}"))
        else:
            self._fire(Trigger.HEARTBEAT)

    def _on_state(self, event: StateReceived, now: float) -> None:
        state = event.state
        if self.offset is None:
            return  # no reference frame yet: the vehicle's frame origin is not known
        if self.offset != (0.0, 0.0):
            state = replace(state, x=state.x + self.offset[0], y=state.y + self.offset[1])
        latest = self._state.time_s if self._state is not None else None
        if self.restart.observe(state.time_s, latest, now):
            self._restarted_from = (latest if latest is not None else math.nan, state.time_s)
            self._fire(Trigger.RESTARTED)
            latest = self._state.time_s if self._state is not None else None
        repeated = latest is not None and state.time_s == latest
        if (latest is not None and state.time_s < latest) or (repeated and self.schedule.realtime):
            self.counters.rejected += 1  # out of order or duplicated on the link
            return
        if not repeated:
            self._state, self._received = state, now
            if self.schedule.realtime:
                jumps = self.clock.jumps
                self.clock.check_state(state.time_s, now)
                self.clock_watch.after(jumps)
        due = self.schedule.on_state(state, repeated, now)
        if isinstance(due, Resend):
            self.counters.resends += 1
            self._outbox.append(due.actuate)
        elif due is not None:
            self._tick(due)

    def _on_origin(self, event: OriginReceived, now: float) -> None:
        if self.config.origin is None or not self.traits.needs_origin:
            return
        offset = ne_offset(self.config.origin, (event.latitude, event.longitude))
        if offset != self.offset:
            self.offset = offset
            self.log.info(
                "EKF origin %.7f, %.7f deg: %.3f m north, %.3f m east of the reference's origin",
                event.latitude,
                event.longitude,
                *offset,
            )
        self.configurator.origin_known()

    def _on_ack(self, ack: CommandAck, now: float) -> None:
        self.configurator.on_ack(ack)

    def _on_timesync(self, event: TimesyncReceived, now: float) -> None:
        if event.tc1 == 0:  # the vehicle's own request: answer with our clock, as asked
            self._outbox.append(TimesyncSend(round(now * 1e9), event.ts1))
            return
        jumps = self.clock.jumps
        self.clock.receive(event.tc1, event.ts1, now)
        self.clock_watch.after(jumps)

    def _on_rejected(self, event: Rejected, now: float) -> None:
        self.counters.rejected += 1
        self.counters.rejected_signature += event.signature
        self.reports.add(event.kind, event.detail)

    def _on_ignored(self, event: Ignored, now: float) -> None:
        self.reports.add(event.kind, event.detail)

    def _on_text(self, event: VehicleText, now: float) -> None:
        self.configurator.last_text = event.text
        if event.severity <= Severity.WARNING:
            self.reports.add(f"vehicle says {event.text}", f"severity {event.severity}")

    def _on_peer(self, event: PeerReport, now: float) -> None:
        if event.changed:
            self._announce(Severity.NOTICE, event.text, "peer")
        else:
            self.log.info("%s", event.text)

    # The tick -------------------------------------------------------------------------------

    def _tick(self, due: TickDue) -> None:
        """Move the phase by what this tick sees, then send what the phase sends."""
        self.counters.overruns += due.missed
        state = self._state
        if state is None or self.phase is Phase.NO_VEHICLE:
            self.schedule.answered(None, due.wake)
            return
        fresh = state.time_s > self._used_time
        self._without_state = 0 if fresh else self._without_state + 1
        sampled_at, act_at = self._sample_and_act_times(due.wake) if due.realtime else (None, None)
        stale = self._without_state >= self.options.state_timeout_ticks
        ready = self.vehicle_armed or not self.options.arm
        trigger = tick_trigger(self.phase, fresh=fresh, stale=stale, ready=ready)
        if trigger is not None:
            self._start_at = due.node_now if sampled_at is None else sampled_at
            self._fire(trigger)
        sends = TICK_SENDS[self.phase]
        if sends is Sends.LAW:
            self._used_time = state.time_s
            out = self.node.track(
                state,
                due.node_now,
                fresh=fresh,
                armed=self.vehicle_armed,
                sampled_at=sampled_at,
                act_at=act_at,
            )
        elif sends is Sends.ZERO or (sends is Sends.ZERO_ONCE_STARTED and self.node.started):
            out = self.node.hold(state, due.node_now, act_at)
        else:
            self.schedule.answered(None, due.wake)
            return
        self._emit(out, due)

    def _emit(self, out: TickOutput, due: TickDue) -> None:
        """Queue a tick's setpoint, say once when the vehicle applies less, record timing."""
        actuate = Actuate(out.setpoint, command=out.command)
        self._outbox.append(actuate)
        self.schedule.answered(actuate, due.wake)
        self.counters.ticks += 1
        if out.scaled and out.step is not None:
            self.reports.add(
                SCALED,
                "({:.2f} N, {:.2f} N, {:.2f} N m) scaled down to ({:.2f} N, "
                "{:.2f} N, {:.2f} N m)".format(*out.step.tau_requested, *out.step.tau),
            )
        age, to_act = self._age_and_time_to_act(due.wake)
        timing = TickTiming(
            wake=due.wake,
            deadline=due.deadline,
            lateness=due.lateness,
            jitter=due.jitter,
            state_age=age,
            missed=due.missed,
            overruns=self.counters.overruns,
            time_to_act=to_act,
        )
        self.timing.record(timing)
        self._outbox.append(Ticked(out, due.node_now, timing))

    # Helpers --------------------------------------------------------------------------------

    def _sample_and_act_times(self, now: float) -> tuple[float | None, float | None]:
        """On our clock [s]: when the latest state was sampled, and when a setpoint sent now
        will act (it acts on arrival); None until the clocks are synced (TIMESYNC), while the
        vehicle's clock does not keep ours, and in lockstep."""
        clock, state = self.clock, self._state
        if not self.schedule.realtime or state is None or not clock.synced:
            return None, None
        if not clock.keeps_time:
            return None, None
        return clock.to_local(state.time_s), now + clock.one_way

    def _age_and_time_to_act(self, now: float) -> tuple[float, float]:
        """[s] the latest state's age at ``now`` (since it was sampled once the clocks are
        synced, since it came before; 0 in lockstep, where the node clock is its time) and from
        ``now`` to the moment a setpoint acts (NaN unsynced, 0 in lockstep)."""
        if self._state is None:
            return math.nan, math.nan
        if not self.schedule.realtime:
            return 0.0, 0.0
        sampled_at, act_at = self._sample_and_act_times(now)
        if sampled_at is None or act_at is None:
            return max(0.0, now - self._received), math.nan
        return max(0.0, now - sampled_at), act_at - now

    def _announce(self, severity: Severity, text: str, event: str) -> None:
        """Log a line (milestone ``event``) and say it to the vehicle in a STATUSTEXT."""
        level = logging.WARNING if severity <= Severity.WARNING else logging.INFO
        self.log.log(level, "%s", text, extra=milestone(event))
        self._outbox.append(Announce(severity, f"guidance: {text}"[:STATUSTEXT_LENGTH]))

    def _system_status(self) -> MavState:
        if self.phase is Phase.TRACKING:
            return MavState.ACTIVE
        if self.phase in (Phase.FAILSAFE, Phase.VEHICLE_LOST):
            return MavState.CRITICAL
        return MavState.STANDBY
