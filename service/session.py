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

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

from protocol.constants import MavState, Severity
from protocol.types import GuidanceStatus, VesselState
from service.config.guidance import GuidanceConfig
from service.core.actuation import Actuation, AllocatedActuation
from service.estimation import Estimation
from service.events import (
    Actuate,
    Announce,
    CommandAck,
    Event,
    Ignored,
    OriginReceived,
    Output,
    PeerReport,
    PositionHealth,
    ReadingReceived,
    Rejected,
    StateReceived,
    Status,
    TimesyncReceived,
    TimesyncSend,
    VehicleHeartbeat,
    VehicleText,
)
from service.node import GuidanceNode
from service.operator import OperatorRequest, reconfigure
from service.options import ServiceOptions, VehicleTraits
from service.phases import CONNECTED, TRANSITIONS, Effect, Phase, Trigger
from service.reporting import Reports, milestone
from service.schedule import LockstepSchedule, RealtimeSchedule, Resend, Schedule, TickDue
from service.tick import SCALED, Counters, Ticker
from service.timesync import ClockSync, PhaseLock
from service.timing import TimingLog
from service.upkeep import Beacon, ClockWatch, Configurator
from service.vehicle_view import (
    VEHICLE_RESTART_CONFIRM,
    VEHICLE_RESTART_STATES,
    Arrival,
    VehicleView,
)

__all__ = [
    "SCALED",
    "VEHICLE_RESTART_CONFIRM",
    "VEHICLE_RESTART_STATES",
    "Counters",
    "GuidanceSession",
]

STATUSTEXT_LENGTH = 50  # [chars] STATUSTEXT.text size
SYSTEM_STATUS = {  # our HEARTBEAT's MAV_STATE in each phase
    Phase.NO_VEHICLE: MavState.STANDBY,
    Phase.CONFIGURING: MavState.STANDBY,
    Phase.TRACKING: MavState.ACTIVE,
    Phase.FAILSAFE: MavState.CRITICAL,
    Phase.VEHICLE_LOST: MavState.CRITICAL,
}
NO_ORIGIN = (
    "no simulation.origin in the guidance file: the reference is taken in the EKF's frame (its "
    "origin is where the boat was at its first GPS fix)"
)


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
        self.options = options = options if options is not None else ServiceOptions()
        options.validate()
        self.config, self.target = config, target
        self.traits = traits = traits if traits is not None else VehicleTraits()
        self.log = log = logger if logger is not None else logging.getLogger("guidance")
        self.reports = Reports(log)
        self.phase, self.counters = Phase.NO_VEHICLE, Counters()
        self.node = GuidanceNode(config, actuation=actuation)
        self.timing = TimingLog(options.timing_capacity)
        self.clock, self.phase_lock = ClockSync(), PhaseLock()
        self.schedule: Schedule = (
            LockstepSchedule(config.period)
            if options.lockstep
            else RealtimeSchedule(config.period, self.phase_lock, log)
        )
        self.vehicle = VehicleView(origin=config.origin, needs_origin=traits.needs_origin)
        self.beacon = Beacon(options.status_rate)
        self.configurator = Configurator(
            options, traits, config.period, origin_wanted=self.vehicle.offset is None, log=log,
            reports=self.reports,
        )  # fmt: skip
        self.clock_watch = ClockWatch(self.clock, log, self.reports)
        self.clock_watch.on_went_back = self._clock_went_back
        self.estimation = (
            Estimation(config, config.estimator, self.reports)
            if config.estimator is not None
            else None
        )
        self.ticker = Ticker(
            self.node, self.vehicle, self.schedule, self.clock, options, self.counters,
            self.timing, self.reports, self.estimation,
        )  # fmt: skip
        self._trigger: Trigger | None = None  # the latest transition's (its effects say it)
        # () -> (peer address or None, changes, drops): set by a loop whose link has a peer rule
        self.peer_info: Callable[[], tuple[str | None, int, int]] | None = None
        if traits.needs_origin and config.origin is None:
            log.warning(NO_ORIGIN)
        self._outbox: list[Output] = []
        self._handlers: dict[type, Callable[[Any, float], list[Output] | None]] = {
            VehicleHeartbeat: self._on_heartbeat, StateReceived: self._on_state,
            ReadingReceived: self._on_reading,
            PositionHealth: self._on_position_health,
            OriginReceived: self._on_origin, CommandAck: self.configurator.on_ack,
            TimesyncReceived: self.clock_watch.on_timesync, Rejected: self._on_rejected,
            Ignored: self.configurator.on_ignored, VehicleText: self.configurator.on_text,
            PeerReport: self._on_peer,
        }  # fmt: skip
        self._effects: dict[Effect, Callable[[], None]] = {
            Effect.CONNECTED: self._connected, Effect.CONFIGURE: self.configurator.begin,
            Effect.TRACK: self._track, Effect.FAILSAFE: self._failsafe,
            Effect.RESUME: self._resume, Effect.LOST: self._lost, Effect.RESTART: self._restart,
        }  # fmt: skip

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
        self._outbox += self._handlers[type(event)](event, now) or ()

    def poll(self, now: float) -> list[Output]:
        """Run what is due at ``now`` [s, wall]; return what to send, in order."""
        connected = self.phase in CONNECTED
        if connected and self.vehicle.silent(now, self.options.heartbeat_timeout):
            self._fire(Trigger.SILENT)
        status = Status(self.status(now)) if self.beacon.status_due(now) else None
        self._outbox += self.beacon.poll(now, SYSTEM_STATUS[self.phase], status)
        if self.phase in CONNECTED:
            self._outbox += self.configurator.poll(now)
            ts1 = self.clock.poll(now) if self.schedule.realtime else None
            if ts1 is not None:
                self._outbox.append(TimesyncSend(0, ts1))
        due = self.schedule.poll(now)
        if due is not None:
            self._tick(due)
        return self.take_outputs()

    def take_outputs(self) -> list[Output]:
        """What the events so far ask to send, without running what is due (the loop sends a
        lockstep answer this way the moment it is decided)."""
        out, self._outbox = self._outbox, []
        return out

    def next_wakeup(self) -> float:
        """When :meth:`poll` next has something to do [s, wall] (sooner if an event comes)."""
        t = min(self.beacon.next_wakeup(), self.schedule.next_wakeup())
        if self.phase in CONNECTED:
            lost_at = self.vehicle.heard_at + self.options.heartbeat_timeout
            t = min(t, lost_at, self.configurator.next_wakeup())
            if self.schedule.realtime:
                t = min(t, self.clock.next_wakeup())
        return t

    def stop(self, now: float) -> list[Output]:
        """The last outputs: one failsafe (zero-force) setpoint."""
        state_time = self.vehicle.latest_time
        setpoint = self.node.failsafe_setpoint(self.schedule.node_now(now), state_time or 0.0)
        return [*self._outbox, Actuate(setpoint, failsafe_stop=True)]

    def status(self, now: float) -> GuidanceStatus:
        """The GUIDANCE_STATUS as of ``now`` [s, wall]."""
        peer = self.peer_info() if self.peer_info is not None else (None, 0, 0)
        return self.ticker.status(now, self.phase, peer)

    # Transitions ----------------------------------------------------------------------------

    def _fire(self, trigger: Trigger | None) -> None:
        """Move by the table's row for (phase, trigger), carrying out its effects; none: stay."""
        transition = TRANSITIONS.get((self.phase, trigger)) if trigger is not None else None
        if transition is not None and trigger is not None:
            self.log.info("phase: %s -> %s (%s)", self.phase.value, transition.target.value,
                          trigger.value)  # fmt: skip
            self.phase, self._trigger = transition.target, trigger
            for effect in transition.effects:
                self._effects[effect]()

    def _connected(self) -> None:
        armed = self.vehicle.armed
        self.log.info("vehicle %d/%d connected (%sarmed)", *self.target, "" if armed else "dis",
                      extra=milestone("vehicle_connected", armed=armed))  # fmt: skip

    def _track(self) -> None:
        if self.node.started:
            self._resume()
        else:
            self.node.start(self.ticker.start_at)
            self.log.info("tracking: the reference starts", extra=milestone("tracking"))

    def _failsafe(self) -> None:
        self.counters.failsafe_events += 1
        if self._trigger is Trigger.UNMEASURED and self.config.estimator is not None:
            why = f"no sensor reading for {self.config.estimator.gap_limit:g} s"
        elif self._trigger is Trigger.UNPOSITIONED:
            why = (f"the vehicle's position source ({self.vehicle.unhealthy}) unhealthy for "
                   f"{self.options.position_timeout:g} s")  # fmt: skip
        else:
            why = f"no new state for {self.options.state_timeout_ticks} ticks"
        self._announce(Severity.WARNING, f"failsafe, {why}", "failsafe")

    def _resume(self) -> None:
        self.node.resume()
        self._announce(Severity.INFO, "tracking resumed", "tracking_resumed")

    def _lost(self) -> None:
        timeout, extra = self.options.heartbeat_timeout, milestone("vehicle_lost")
        self.log.warning("vehicle %d/%d lost: no HEARTBEAT for %g s", *self.target, timeout,
                         extra=extra)  # fmt: skip

    def _restart(self) -> None:
        """A new vehicle process: follow its clock, arm it again if we arm (it starts disarmed);
        the reference and the estimate carry on."""
        again = "; arming it again" if self.options.arm else ""
        self.log.warning(
            "vehicle restarted (its clock went back from %.2f s to %.2f s: a new process, or its "
            "clock reset); following its new clock%s", *self.vehicle.restarted_from, again,
            extra=milestone("vehicle_restarted"),
        )  # fmt: skip
        self.node.forget_vehicle(node_clock_went_back=not self.schedule.realtime)
        self.vehicle.forget()
        if self.estimation is not None:
            self.estimation.forget()
        self.clock.reset()
        self.schedule.restart()
        self.configurator.begin()

    # Incoming -------------------------------------------------------------------------------

    def _clock_went_back(self, vehicle_time: float) -> None:
        """TIMESYNC shows the vehicle's clock went back: follow its new clock now, as on a
        restart, rather than drop its states until the restart detector is sure."""
        if self.vehicle.clock_went_back(vehicle_time):
            self._fire(Trigger.RESTARTED)

    def _on_heartbeat(self, hb: VehicleHeartbeat, now: float) -> None:
        self.configurator.on_heartbeat(hb.armed, hb.custom_mode)
        changed = self.vehicle.heard(hb.armed, now)
        if self.phase not in CONNECTED:
            self._fire(Trigger.HEARTBEAT)
        elif changed:
            state = "armed" if hb.armed else "disarmed"
            self.log.info("vehicle %s", state, extra=milestone(f"vehicle_{state}"))

    def _on_position_health(self, event: PositionHealth, now: float) -> None:
        if self.vehicle.position_health(event.unhealthy):
            if event.unhealthy:
                text = f"vehicle says its position source is unhealthy: {event.unhealthy}"
                self.log.warning("%s", text, extra=milestone("position_unhealthy"))
            else:
                text = "vehicle says its position source is healthy again"
                self.log.info("%s", text, extra=milestone("position_healthy"))

    def _on_state(self, event: StateReceived, now: float) -> None:
        vehicle, realtime = self.vehicle, self.schedule.realtime
        state = vehicle.framed(event.state)
        if state is None:
            return  # no reference frame yet: the vehicle's frame origin is not known
        if vehicle.restarts_with(state, now):
            self._fire(Trigger.RESTARTED)
        arrival = vehicle.accept(state, now, realtime=realtime)
        if arrival is Arrival.REJECTED:
            self.counters.count_rejected()
            if realtime and state.time_s < (vehicle.latest_time or 0.0):  # older: gone back?
                self.clock.ask_now(now)  # TIMESYNC will say
            return
        if arrival is Arrival.NEW and realtime:
            self.clock_watch.on_state(state.time_s, now)
        due = self.schedule.on_state(state, arrival is Arrival.REPEATED, now)
        if isinstance(due, Resend):
            self.counters.resends += 1
            self._outbox.append(due.actuate)
        elif due is not None:
            self._tick(due)

    def _on_reading(self, event: ReadingReceived, now: float) -> None:
        """A sensor reading to the estimator, at the time it was taken on our clock; one that
        measures nothing, or everything, is also the vehicle's state stream (its clock)."""
        reading, estimation = event.reading, self.estimation
        if estimation is None:  # a codec gives readings only to a session that estimates
            self.counters.count_rejected()
            return
        framed = self.vehicle.framed(VesselState.of(reading.time_s, reading.values))
        if framed is None:
            return  # no reference frame yet: the vehicle's frame origin is not known
        v = framed
        reading = dataclasses.replace(reading, values=(v.x, v.y, v.psi, v.u, v.v, v.r))
        if reading.measured:
            realtime, clock = self.schedule.realtime, self.clock
            if not realtime:
                taken_at = reading.time_s  # the node clock is the vehicle's
            elif clock.synced and clock.keeps_time:
                taken_at = clock.to_local(reading.time_s)
            else:
                taken_at = now  # until TIMESYNC says the offset: taken as it arrived
            estimation.observe(reading, taken_at)
        if not reading.measured or reading.full:
            self._on_state(StateReceived(VesselState.of(reading.time_s, event.reading.values)), now)

    def _on_origin(self, event: OriginReceived, now: float) -> None:
        self.vehicle.set_origin(event.latitude, event.longitude, self.log)
        self.configurator.origin_known()

    def _on_rejected(self, event: Rejected, now: float) -> None:
        self.counters.count_rejected(event.signature)
        self.reports.add(event.kind, event.detail)

    def _on_peer(self, event: PeerReport, now: float) -> None:
        if event.changed:
            self._announce(Severity.NOTICE, event.text, "peer")
        else:
            self.log.info("%s", event.text)

    def reconfigure(self, request: OperatorRequest) -> None:
        """Answer an operator's request (`service.operator`): the allocation changes from the
        next tick on, said in one line (logged, and to the vehicle)."""
        actuation = self.node.actuation
        allocated = actuation if isinstance(actuation, AllocatedActuation) else None
        reply, line = reconfigure(allocated, request, self.counters.ticks + 1)
        if line is not None:
            self._announce(Severity.WARNING, line, "actuators")
        request.reply = reply
        request.done.set()

    def _tick(self, due: TickDue) -> None:
        """Move the phase by what this tick sees, then send what the phase sends."""
        self._fire(self.ticker.trigger(due, self.phase))
        self._outbox += self.ticker.send(due, self.phase)

    def _announce(self, severity: Severity, text: str, event: str) -> None:
        """Log a line (milestone ``event``) and say it to the vehicle in a STATUSTEXT."""
        level = logging.WARNING if severity <= Severity.WARNING else logging.INFO
        self.log.log(level, "%s", text, extra=milestone(event))
        self._outbox.append(Announce(severity, f"guidance: {text}"[:STATUSTEXT_LENGTH]))
