"""The SITL vehicle's physics and rules, free of sockets and clocks.

:class:`SimulatedVessel` holds the true vessel state and applies force setpoints the way an
autopilot would:

* disarmed, it applies no force;
* armed, it holds the latest accepted setpoint (zero-order hold) until a newer one arrives;
* a setpoint older than ``setpoint_timeout`` gives zero force (and one event to report);
* a setpoint whose ``seq`` is not newer than the last accepted one is rejected (stale,
  duplicated or reordered on the link), unless it was computed from a newer state
  (``state_time_s``): a restarted guidance service, whose ``seq`` starts again at 1, is obeyed
  from its first setpoint (one sender's ``seq`` and state time grow together, so this lets no
  duplicated or reordered setpoint through);
* a failsafe setpoint gives zero force;
* with actuators (``guidance.actuators``) it takes the allocation's commands
  (GUIDANCE_ACTUATOR_SETPOINT, paired with the force setpoint of the same ``seq``) and the hull
  gets what its actuators make following them (`plant_sim.actuators`: spin-up, turn rates,
  thrust maps, ``simulation.actuator_faults``); whatever gives zero force above spins them
  down; a setpoint whose commands did not arrive holds the last ones (counted);
* until the first setpoint that can act (armed, not failsafe) the vessel holds the scenario's
  initial state (the run begins when the guidance takes it over, as a vessel on its mooring
  would), while the clock runs.

:meth:`SimulatedVessel.advance` integrates the true plant up to a time, splitting the interval
at every event that changes the applied force (a timeout expiring) and at every control tick
``t_k = k T`` of the scenario, where it emits one record row: the same rows as the in-process
simulator, so the SITL writes the same ``timeseries.csv``.

The autopilot's rules are a phase table (`VehiclePhase`, `TRANSITIONS`): disarmed, armed
(holding the latest setpoint), and timed out (armed, the setpoint held too old); the vessel's
events for the log and STATUSTEXT are the effects of its rows.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from plant_sim.actuators import ActuatorPlant
from plant_sim.closed_loop import plant_rhs
from plant_sim.disturbance import Disturbance
from plant_sim.integrator import rk4_step
from plant_sim.scenario import Scenario
from plant_sim.sensors import QUANTITIES, Measurement, SensorSuite
from protocol.types import ActuatorSetpoint, ForceSetpoint, GuidanceContext, Vec3, VesselState
from service.core.actuators import ActuatorCommand, thrust_for_speed
from service.record.timeseries import COLUMNS, ESTIMATION_COLUMNS, NAN3, row

ZERO: Vec3 = (0.0, 0.0, 0.0)
RowSink = Callable[[Sequence[float]], None]


class VehiclePhase(enum.Enum):
    """The SITL autopilot's mode."""

    DISARMED = "disarmed"  # no force
    ARMED = "armed"  # the latest setpoint held (zero for a failsafe one)
    TIMED_OUT = "timed out"  # armed, the setpoint held older than the timeout: zero force


class VehicleTrigger(enum.Enum):
    """What moves the autopilot from one mode to another."""

    ARM = "MAV_CMD_COMPONENT_ARM_DISARM 1"
    DISARM = "MAV_CMD_COMPONENT_ARM_DISARM 0"
    SETPOINT = "an accepted setpoint"
    TIMEOUT = "the setpoint held is older than setpoint_timeout"


@dataclass(frozen=True, slots=True)
class VehicleTransition:
    """One row: in ``source``, ``trigger`` leads to ``target``; ``event`` (milestone name,
    text) is what the vehicle says of it, None: nothing."""

    source: VehiclePhase
    trigger: VehicleTrigger
    target: VehiclePhase
    event: tuple[str, str] | None


_V, _VT = VehiclePhase, VehicleTrigger


def record_columns(scenario: Scenario) -> tuple[str, ...]:
    """The vessel's rows: :data:`COLUMNS`, and with an estimator in the guidance
    :data:`ESTIMATION_COLUMNS` too (the newest pose measured since the last row, and the state
    the guidance's setpoint was computed from, from its context)."""
    return COLUMNS + (ESTIMATION_COLUMNS if scenario.guidance.estimator else ())


TRANSITIONS: dict[tuple[VehiclePhase, VehicleTrigger], VehicleTransition] = {
    (t.source, t.trigger): t
    for t in (
        VehicleTransition(_V.DISARMED, _VT.ARM, _V.ARMED, ("armed", "armed")),
        VehicleTransition(_V.ARMED, _VT.DISARM, _V.DISARMED, ("disarmed", "disarmed")),
        VehicleTransition(_V.ARMED, _VT.TIMEOUT, _V.TIMED_OUT, ("setpoint_timeout", "")),
        VehicleTransition(
            _V.TIMED_OUT, _VT.SETPOINT, _V.ARMED, ("setpoints_resumed", "setpoints resumed")
        ),
        VehicleTransition(_V.TIMED_OUT, _VT.DISARM, _V.DISARMED, ("disarmed", "disarmed")),
    )
}


@dataclass
class VehicleCounters:
    """What the vehicle accepted and rejected."""

    setpoints_accepted: int = 0
    setpoints_stale_seq: int = 0  # seq not newer than the last accepted
    setpoints_rejected: int = 0  # failed decoding/validation or addressed elsewhere
    actuators_missing: int = 0  # a setpoint whose actuator commands did not arrive: held
    timeouts: int = 0  # setpoint-timeout events (zero force applied)
    arm_changes: int = 0
    messages_rejected: int = 0
    events: list[tuple[str, str]] = field(default_factory=list)  # (milestone, text), unsent


class SimulatedVessel:
    """True plant plus autopilot rules of the SITL vehicle.

    Parameters
    ----------
    scenario : Scenario
        Truth vessel, disturbance, initial state and control period.
    setpoint_timeout : float
        Age [s, simulated time] after which a held setpoint gives zero force.
    row_sink : callable, optional
        Receives one row of :data:`service.record.timeseries.COLUMNS` per control tick.
    """

    def __init__(
        self,
        scenario: Scenario,
        setpoint_timeout: float | None = None,
        row_sink: RowSink | None = None,
        disturbance: Disturbance | None = None,
    ) -> None:
        self.scenario = scenario
        self.period = scenario.guidance.period  # [s] record interval
        self.max_step = self.period / scenario.substeps  # [s] RK4 step bound
        self.timeout = scenario.setpoint_timeout if setpoint_timeout is None else setpoint_timeout
        self.disturbance = disturbance if disturbance is not None else scenario.disturbance()
        self.row_sink = row_sink
        self._rows: list[tuple[float, ...]] = []  # recorded, not yet handed to the sink
        self.t = 0.0  # simulated time [s]
        self.x: tuple[float, ...] = (*scenario.eta0, *scenario.nu0)
        self.phase = VehiclePhase.DISARMED
        self.counters = VehicleCounters()
        self._tau_cmd: Vec3 = ZERO
        self._failsafe_cmd = True
        self._sp_time = -math.inf  # simulated time the held setpoint was accepted [s]
        self._last_seq = -1
        self._last_state_time = -math.inf  # state_time_s of the last accepted setpoint [s]
        self._context: GuidanceContext | None = None
        self._next_row = 0  # index k of the next control tick to record
        self._released = False  # guidance has taken over: from then on the plant moves
        sensors = scenario.sensors
        # The exact state needs no sensors: the session sends it (ODOMETRY) as it is.
        self.sensors: SensorSuite | None = (
            sensors.suite() if sensors is not None and sensors.profile != "ideal" else None
        )
        self._delivered: list[Measurement] = []  # sensor readings arrived, not yet taken
        self.columns = record_columns(scenario)
        self._pose_measured = list(NAN3)  # x, y, psi since the last row
        acts = scenario.guidance.actuators
        self.actuators = None if acts is None else ActuatorPlant(acts, scenario.actuator_faults)
        self._commands: tuple[ActuatorCommand, ...] = () if acts is None else acts.at_rest()
        self._arrived: tuple[int, tuple[ActuatorCommand, ...]] | None = None  # (seq, commands)

    # Commands ---------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        """Armed (holding a setpoint, or timed out)."""
        return self.phase is not VehiclePhase.DISARMED

    def set_armed(self, armed: bool) -> None:
        """Arm or disarm (MAV_CMD_COMPONENT_ARM_DISARM)."""
        was = self.armed
        self._fire(VehicleTrigger.ARM if armed else VehicleTrigger.DISARM)
        self.counters.arm_changes += self.armed != was

    def _fire(self, trigger: VehicleTrigger) -> None:
        """Move by the table's row for (phase, trigger), saying its event; none: stay."""
        transition = TRANSITIONS.get((self.phase, trigger))
        if transition is None:
            return
        self.phase = transition.target
        if transition.event is not None:
            name, text = transition.event
            if trigger is VehicleTrigger.TIMEOUT:
                self.counters.timeouts += 1
                text = f"setpoint timeout: no setpoint for {self.timeout:g} s, applying zero force"
            self.counters.events.append((name, text))

    def on_setpoint(self, sp: ForceSetpoint, now: float) -> bool:
        """Accept a decoded setpoint at simulated time ``now``; False if rejected as stale."""
        if sp.seq <= self._last_seq and sp.state_time_s <= self._last_state_time:
            self.counters.setpoints_stale_seq += 1
            return False
        self._last_seq = sp.seq
        self._last_state_time = sp.state_time_s
        self._tau_cmd = (sp.surge, sp.sway, sp.yaw)
        self._failsafe_cmd = sp.failsafe
        if self.actuators is not None and not sp.failsafe:
            arrived = self._arrived
            if arrived is not None and arrived[0] == sp.seq:
                self._commands = arrived[1]
            else:  # lost on the link, or a guidance that does not allocate: hold the last
                self.counters.actuators_missing += 1
        self._sp_time = now
        # The run begins with the first setpoint that can act (armed, not failsafe): not at
        # arming, whose HEARTBEAT the guidance may miss on a lossy link.
        self._released = self._released or (self.armed and not sp.failsafe)
        if sp.context is not None:
            self._context = sp.context
        self._fire(VehicleTrigger.SETPOINT)
        self.counters.setpoints_accepted += 1
        return True

    def on_actuators(self, sp: ActuatorSetpoint) -> None:
        """Keep the allocation's commands for the force setpoint of their ``seq`` (the
        speeds through each actuator's thrust map); a vehicle without actuators counts them
        rejected."""
        acts = self.actuators
        if acts is None or len(sp.speeds) != len(acts.actuators.actuators):
            self.counters.setpoints_rejected += 1
            return
        self._arrived = (sp.seq, tuple(
            ActuatorCommand(thrust_for_speed(a, n), angle)
            for a, n, angle in zip(acts.actuators.actuators, sp.speeds, sp.angles, strict=True)
        ))  # fmt: skip

    # Physics ----------------------------------------------------------------------------

    def _acting(self, now: float) -> bool:
        """Whether the held setpoint acts at simulated time ``now`` (else zero force)."""
        if self.phase is not VehiclePhase.ARMED or self._failsafe_cmd:
            return False
        return now - self._sp_time <= self.timeout

    def applied_force(self, now: float) -> Vec3:
        """The force the held setpoint asks at simulated time ``now`` (with actuators: what
        the guidance says its commands make)."""
        return self._tau_cmd if self._acting(now) else ZERO

    def _hull_force(self, t: float, h: float) -> Vec3:
        """The force on the hull over ``[t, t + h]``: the setpoint's, or what the actuators
        make following their commands (spun down when nothing acts)."""
        acts = self.actuators
        if acts is None:
            return self.applied_force(t)
        if self._acting(t):
            acts.command(self._commands)
        else:
            acts.stop()
        return acts.step(t, h, self.x[3])

    def state(self) -> VesselState:
        """The true state now (psi continuous)."""
        x = self.x
        return VesselState.of(self.t, x)

    def advance(self, until: float) -> None:
        """Integrate the true plant from the current time to ``until`` [s]."""
        while self.t < until - 1e-12:
            t = self.t
            next_row = self._next_row * self.period
            if next_row <= t + 1e-12:
                self._record(t)
                self._next_row += 1
                continue
            end = min(until, next_row, t + self.max_step)
            expiry = self._sp_time + self.timeout
            if t < expiry < end and self.armed and not self._failsafe_cmd:
                end = expiry
            self._sense(t)
            if self._released:
                tau = self._hull_force(t, end - t)
                rhs = plant_rhs(self.scenario.truth, self.disturbance, tau)
                self.x = rk4_step(rhs, t, self.x, end - t)
            self.t = end
            self._check_timeout(end)
        self._sense(self.t)  # what arrives at ``until`` is there to send at it

    def _sense(self, t: float) -> None:
        """The sensors at a physics step (a stream takes nothing twice at one time)."""
        if self.sensors is not None:
            arrived = self.sensors.step(t, self.x)
            for m in arrived:
                for name, value in zip(m.measures, m.values, strict=True):
                    i = QUANTITIES.index(name)  # x, y, psi first, as in the record's pose
                    if i < len(self._pose_measured):
                        self._pose_measured[i] = value
            self._delivered += arrived

    def take_readings(self) -> list[Measurement]:
        """The sensor readings that arrived since the last call, in order."""
        out, self._delivered = self._delivered, []
        return out

    def finish(self) -> None:
        """Record the row of the current tick if time stands on one not yet recorded (the last
        row of a run, after its setpoint has been applied)."""
        if self._next_row * self.period <= self.t + 1e-12:
            self._record(self.t)
            self._next_row += 1

    def _check_timeout(self, now: float) -> None:
        if self._sp_time > -math.inf and now - self._sp_time > self.timeout:
            self._fire(VehicleTrigger.TIMEOUT)

    def _record(self, t: float) -> None:
        if self.row_sink is None:
            return
        self._check_timeout(t)
        tau = self.applied_force(t)
        b = self.disturbance(t)
        c = self._context
        ref = (c.ref_x, c.ref_y, c.ref_psi) if c else NAN3
        b_hat = (c.bhat_surge, c.bhat_sway, c.bhat_yaw) if c else NAN3
        line = row(t=t, state=self.x, reference=ref, tau=tau, b=b, b_hat=b_hat)
        if len(self.columns) > len(COLUMNS):
            estimate = c.estimate if c else NAN3 + NAN3
            line = (*line, *self._pose_measured, *estimate)
            self._pose_measured = list(NAN3)
        self._rows.append(line)

    def flush_rows(self) -> None:
        """Hand recorded rows to the sink. Kept apart from :meth:`advance` so a lockstep vehicle
        can send its next state first and format rows while the controller computes."""
        if self.row_sink is not None:
            for recorded in self._rows:
                self.row_sink(recorded)
        self._rows.clear()

    def take_events(self) -> list[tuple[str, str]]:
        """Events since the last call, ``(milestone name, text)`` (for STATUSTEXT and the
        log)."""
        events, self.counters.events = self.counters.events, []
        return events
