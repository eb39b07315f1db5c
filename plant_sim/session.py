"""The SITL vehicle's side of the link, without the link: :class:`VehicleSession`.

Sans-IO like the guidance session (:mod:`service.session`): the loop (:mod:`plant_sim.serve`)
decodes what arrives into the typed events below, hands them to :meth:`VehicleSession.receive`,
sends what :meth:`VehicleSession.poll` returns and sleeps until
:meth:`VehicleSession.next_wakeup`. ``now`` is always the loop's monotonic clock [s]; the
physics and the setpoint rules are :class:`~plant_sim.vehicle.SimulatedVessel`'s.

Two clocks:

* real time: simulated time is ``now - start``; the plant is integrated up to the arrival of
  each setpoint, so a setpoint acts from the moment it arrives; the state goes out every
  ``state_period`` (MavCmd.SET_MESSAGE_INTERVAL may change it);
* lockstep: simulated time advances one control period per setpoint computed from the current
  state, so a run goes as fast as the loop turns and is deterministic; the current state is
  sent again every `LOCKSTEP_RESEND` of wall time while no such setpoint comes.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from plant_sim.scenario import Scenario
from plant_sim.vehicle import SimulatedVessel
from protocol.constants import NS_PER_S, EstimatorType, MavCmd, MavResult, MsgId, Severity
from protocol.mapping import usec_from_seconds
from protocol.types import ActuatorSetpoint, ForceSetpoint, SensorReading, VesselState
from service.reporting import Reports, milestone
from service.upkeep import HEARTBEAT_PERIOD

LOCKSTEP_RESEND = 0.05  # [s] wall time before the current state is sent again
ROUND_TRIP_WINDOW = 2**17  # round trips kept for the figures (about 22 min at 100 Hz)
MAX_STATE_RATE = 1000.0  # [Hz] fastest state stream a MavCmd.SET_MESSAGE_INTERVAL may ask
SENT_AT_KEPT = 256  # [-] state send times remembered for the round-trip figures
STATUSTEXT_LENGTH = 50  # [chars]
NO_READING = (math.nan,) * 6  # a clock reading's values and sigmas: nothing measured


log = logging.getLogger("plant_sim")


# Events in ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SetpointReceived:
    """A decoded GUIDANCE_FORCE_SETPOINT addressed to this vehicle by its own system."""

    setpoint: ForceSetpoint


@dataclass(frozen=True, slots=True)
class ActuatorsReceived:
    """A decoded GUIDANCE_ACTUATOR_SETPOINT addressed to this vehicle by its own system: the
    commands of the force setpoint of the same seq, which follows."""

    setpoint: ActuatorSetpoint


@dataclass(frozen=True, slots=True)
class CommandReceived:
    """A COMMAND_LONG addressed to this vehicle (``reply_to``: its sender's ids)."""

    command: int
    param1: float
    param2: float
    reply_to: tuple[int, int]


@dataclass(frozen=True, slots=True)
class TimesyncRequest:
    """A TIMESYNC request (``tc1 == 0``) to answer with this vehicle's clock."""

    ts1: int


@dataclass(frozen=True, slots=True)
class PeerHeartbeat:
    """A HEARTBEAT from system ``system`` (a new one is answered at once)."""

    system: int


@dataclass(frozen=True, slots=True)
class Rejected:
    """A message refused (corrupt, not our dialect, a bad setpoint, failed signing).

    ``setpoint``: it was a setpoint (counted apart); ``announce``: also say it in a STATUSTEXT.
    """

    kind: str
    detail: str
    setpoint: bool = False
    announce: str = ""


Event = (
    SetpointReceived
    | ActuatorsReceived
    | CommandReceived
    | TimesyncRequest
    | PeerHeartbeat
    | Rejected
)

# Outputs -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SendState:
    """The state message(s) (ODOMETRY)."""

    state: VesselState


@dataclass(frozen=True, slots=True)
class SendReading:
    """A sensor reading (ODOMETRY of what was measured), or the vehicle's clock (a reading
    that measures nothing) in place of the state when the vessel has sensors."""

    reading: SensorReading
    source: EstimatorType


@dataclass(frozen=True, slots=True)
class SendGcs:
    """What a ground station needs: attitude, positions, SYS_STATUS error counts."""

    state: VesselState
    rejected: int


@dataclass(frozen=True, slots=True)
class SendHeartbeat:
    """HEARTBEAT as a surface boat, with the armed flag."""

    armed: bool


@dataclass(frozen=True, slots=True)
class SendAck:
    """COMMAND_ACK of ``command`` to ``reply_to``."""

    command: int
    result: int
    reply_to: tuple[int, int]


@dataclass(frozen=True, slots=True)
class SendTimesync:
    """TIMESYNC answer."""

    tc1: int
    ts1: int


@dataclass(frozen=True, slots=True)
class SendText:
    """STATUSTEXT."""

    severity: int
    text: str


Output = SendState | SendReading | SendGcs | SendHeartbeat | SendAck | SendTimesync | SendText


class VehicleSession:
    """The SITL vehicle's protocol logic around a :class:`SimulatedVessel` (module notes).

    Parameters
    ----------
    scenario : Scenario
        Control period, state and ground-station rates.
    vessel : SimulatedVessel
        The physics and setpoint rules.
    lockstep : bool
        Advance one control period per setpoint on the current state.
    duration : float
        Simulated time to run [s].
    """

    def __init__(
        self, scenario: Scenario, vessel: SimulatedVessel, *, lockstep: bool, duration: float
    ) -> None:
        self.scenario = scenario
        self.vessel = vessel
        self.lockstep = lockstep
        self.duration = duration
        self.period = scenario.guidance.period  # [s]
        self.state_period = 1.0 / scenario.state_rate  # [s] real-time state interval
        self._gcs_period = 1.0 / scenario.gcs_rate  # [s]
        self._gcs_every = max(1, round(self._gcs_period / self.period))  # [ticks] lockstep
        self._last_tick = round(duration / self.period)  # lockstep: the final step index
        self.done = False
        self.ticks = 0
        self.round_trips: deque[float] = deque(maxlen=ROUND_TRIP_WINDOW)  # [s]
        self._sent_at: dict[int, float] = {}  # state usec -> wall time sent [s]
        self._peers: set[int] = set()
        self.reports = Reports(log)  # problems per kind, the first of each logged
        self._outbox: list[Output] = []
        self._start = math.nan  # wall [s] at simulated time 0 (real time)
        self._k = 0  # lockstep step index
        self._step_unbooked = False  # lockstep: its rows and ground-station messages are due
        self._next_heartbeat = -math.inf  # wall [s]
        self._state_sent = -math.inf  # wall [s] of the latest state sent (lockstep resend)
        self._next_state = 0.0  # simulated [s] (real time)
        self._next_gcs = 0.0  # simulated [s] (real time)
        self.first_setpoint_wall = math.nan  # wall [s]
        self.loop_wall = 0.0  # [s] wall from the first setpoint to the latest
        self._handlers: dict[type, Callable[[Any, float, float], None]] = {
            SetpointReceived: self._on_setpoint,
            ActuatorsReceived: lambda event, t, now: self.vessel.on_actuators(event.setpoint),
            PeerHeartbeat: self._on_peer,
            CommandReceived: self._command,
            TimesyncRequest: self._on_timesync,
            Rejected: self._on_rejected,
        }

    # Public API -----------------------------------------------------------------------------

    def start(self, now: float) -> None:
        """Simulated time 0 is ``now`` (real time)."""
        self._start = now

    def sim_time(self, now: float) -> float:
        """Simulated time at wall ``now`` [s]."""
        if self.lockstep:
            return self.vessel.t
        return min(now - self._start, self.duration)

    def receive(self, event: Event, now: float) -> None:
        """Handle one event that arrived at ``now`` [s, wall]."""
        t = self.sim_time(now)
        if not self.lockstep:
            self.vessel.advance(t)  # the plant reaches the message's arrival first
        self._handlers[type(event)](event, t, now)

    def _on_peer(self, event: PeerHeartbeat, t: float, now: float) -> None:
        if event.system not in self._peers:
            # A new peer: answer at once rather than at the next 1 Hz beat (a udpin link can
            # send only after it has heard from someone).
            self._peers.add(event.system)
            self._outbox.append(SendHeartbeat(self.vessel.armed))

    def _on_timesync(self, event: TimesyncRequest, t: float, now: float) -> None:
        # This vehicle's clock is the one its states are stamped with (simulated time).
        self._outbox.append(SendTimesync(max(1, round(t * NS_PER_S)), event.ts1))

    def _on_rejected(self, event: Rejected, t: float, now: float) -> None:
        counters = self.vessel.counters
        if event.setpoint:
            counters.setpoints_rejected += 1
        else:
            counters.messages_rejected += 1
        if self.reports.add(event.kind, event.detail) and event.announce:
            self._outbox.append(SendText(Severity.WARNING, event.announce))

    def poll(self, now: float) -> list[Output]:
        """Run what is due at ``now`` [s, wall]; return what to send, in order."""
        box = self._outbox
        if self._step_unbooked:
            self._step_unbooked = False  # lockstep: its rows and ground-station messages are due
            self.vessel.flush_rows()
            if self._k % self._gcs_every == 0:
                box.append(SendGcs(self.vessel.state(), self._rejected()))
        if not self.done:
            if self.lockstep:
                if now - self._state_sent >= LOCKSTEP_RESEND:
                    self._send_state(now)
            else:
                self._realtime(now)
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD
            box.append(SendHeartbeat(self.vessel.armed))
        self._events()
        out, self._outbox = box, []
        return out

    def take_outputs(self) -> list[Output]:
        """What the events so far ask to send, without running what is due (the loop sends a
        lockstep state this way as soon as it is stepped)."""
        out, self._outbox = self._outbox, []
        return out

    def next_wakeup(self) -> float:
        """When :meth:`poll` next has something to do [s, wall]."""
        if self._step_unbooked:
            return -math.inf
        t = self._next_heartbeat
        if self.done:
            return t
        if self.lockstep:
            return min(t, self._state_sent + LOCKSTEP_RESEND)
        next_sim = min(self._next_state, self._next_gcs, self.duration)
        return min(t, self._start + next_sim)

    # Setpoints ------------------------------------------------------------------------------

    def _on_setpoint(self, event: SetpointReceived, t: float, now: float) -> None:
        sp = event.setpoint
        vessel = self.vessel
        usec = usec_from_seconds(sp.state_time_s)
        sent = self._sent_at.pop(usec, None)
        if sent is not None:
            self.round_trips.append(now - sent)
        current = usec == usec_from_seconds(vessel.t)
        if self.lockstep and not current:
            vessel.counters.setpoints_stale_seq += 1
            return
        if not vessel.on_setpoint(sp, t):
            return
        if math.isnan(self.first_setpoint_wall):
            self.first_setpoint_wall = now
        self.loop_wall = now - self.first_setpoint_wall
        if self.lockstep and current and not self.done:
            self._step(now)

    def _step(self, now: float) -> None:
        """Lockstep: one control period on, the new state out at once."""
        vessel = self.vessel
        self.ticks += 1
        if self._k >= self._last_tick:
            vessel.finish()
            self.done = True
            return
        self._k += 1
        vessel.advance(self._k * self.period)
        self._send_state(now)
        # The rows and the ground station's messages wait for the next poll: the loop sends
        # the state first (take_outputs), and the controller works while we do them.
        self._step_unbooked = True

    # Real time ------------------------------------------------------------------------------

    def _realtime(self, now: float) -> None:
        vessel = self.vessel
        t = self.sim_time(now)
        vessel.advance(t)
        if t >= self.duration:
            vessel.finish()
            self.done = True
            return
        vessel.flush_rows()
        self._send_readings()  # each as soon as it arrives
        if t >= self._next_state:
            self._send_state(now)
            self.ticks += 1
            self._next_state += self.state_period
            if self._next_state < t:  # fell behind: skip, do not burst
                self._next_state = t + self.state_period
        if t >= self._next_gcs:
            self._outbox.append(SendGcs(vessel.state(), self._rejected()))
            self._next_gcs = max(self._next_gcs + self._gcs_period, t)

    # Helpers --------------------------------------------------------------------------------

    def _send_state(self, now: float) -> None:
        state = self.vessel.state()
        if self.vessel.sensors is None:
            self._outbox.append(SendState(state))
        else:  # what the sensors delivered by now, then the clock: the truth stays here
            self.vessel.advance(state.time_s)
            self._send_readings()
            clock = SensorReading(time_s=state.time_s, values=NO_READING, sigma=NO_READING)
            self._outbox.append(SendReading(clock, EstimatorType.UNKNOWN))
        self._state_sent = now
        sent_at = self._sent_at
        sent_at[usec_from_seconds(state.time_s)] = now
        if len(sent_at) > SENT_AT_KEPT:
            for key in sorted(sent_at)[: -SENT_AT_KEPT // 2]:
                del sent_at[key]

    def _send_readings(self) -> None:
        for m in self.vessel.take_readings():
            self._outbox.append(SendReading(m.reading(), m.source))

    def _rejected(self) -> int:
        c = self.vessel.counters
        return c.setpoints_rejected + c.messages_rejected

    def _events(self) -> None:
        """Vessel events (arming, timeouts) as STATUSTEXT and on the log."""
        for name, text in self.vessel.take_events():
            timeout = name == "setpoint_timeout"
            level = logging.WARNING if timeout else logging.INFO
            log.log(level, "t=%.2f s: %s", self.vessel.t, text, extra=milestone(name))
            self._outbox.append(
                SendText(Severity.WARNING if timeout else Severity.INFO, text[:STATUSTEXT_LENGTH])
            )

    def _command(self, cmd: CommandReceived, t: float, now: float) -> None:
        result = MavResult.UNSUPPORTED
        if cmd.command == MavCmd.COMPONENT_ARM_DISARM:
            if cmd.param1 in (0.0, 1.0):
                self.vessel.set_armed(cmd.param1 == 1.0)
                result = MavResult.ACCEPTED
            else:
                result = MavResult.DENIED
        elif cmd.command == MavCmd.SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(cmd.param1, cmd.param2)
        self._outbox.append(SendAck(cmd.command, result, cmd.reply_to))
        self._outbox.append(SendHeartbeat(self.vessel.armed))

    def _set_message_interval(self, message_id: float, interval_us: float) -> MavResult:
        """MAV_CMD_SET_MESSAGE_INTERVAL for ODOMETRY, the stream the service paces:
        ``interval_us`` > 0 sets it (at most `MAX_STATE_RATE`), 0 restores the scenario's rate,
        -1 (off) is denied (the vehicle's state is not optional). In lockstep the state goes
        out once per step whatever the interval."""
        if message_id != MsgId.ODOMETRY:
            return MavResult.UNSUPPORTED
        if interval_us == 0.0:
            self.state_period = 1.0 / self.scenario.state_rate
        elif math.isfinite(interval_us) and interval_us >= 1e6 / MAX_STATE_RATE:
            self.state_period = interval_us * 1e-6
        else:
            return MavResult.DENIED
        log.info("ODOMETRY every %g ms, as the service asked", self.state_period * 1e3)
        return MavResult.ACCEPTED
