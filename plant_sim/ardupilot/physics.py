"""Sans-IO physics of an omni CyberShip II for ArduPilot's JSON backend.

Per new servo packet: the motor PWM -> thrust -> body force ``tau`` through the vessel's
declared frame (:mod:`service.core.thrusters`), or, with RC passthrough (``actuators``), the
servo outputs -> each actuator's command (`service.core.passthrough`) -> what the actuators
make following it (`plant_sim.actuators`: spin-up, turn rates, thrust maps, faults), then the
truth model (:mod:`service.core.model`'s
``body_acceleration``, the equations the in-process simulator integrates) with the scenario's
disturbance is advanced by ``1 / frame_rate`` with ``tau`` held. The reply carries what
ArduPilot's simulated sensors need, in its frames:

- ``gyro`` = (0, 0, r) [rad/s], body FRD (the boat stays level: 3 DOF).
- ``accel_body`` the specific force the accelerometer measures, body FRD [m/s^2]: the body
  acceleration minus gravity, ``(u_dot - r v, v_dot + r u, 0) - (0, 0, g)``; a boat at rest
  reads (0, 0, -g).
- ``position`` (x, y, 0) [m] NED from ArduPilot's home, ``velocity`` ``R(psi) (u, v)`` and 0
  [m/s] NED, ``attitude`` (0, 0, psi) [rad].

The model's ``x`` is north, ``y`` east and ``psi`` the heading from north, so NED needs no
conversion. The IMU sits at the model's origin (the point ``tau`` refers to).

Speed
    ArduPilot steps the physics at SIM_RATE_HZ (800 Hz, see the parameter file), so a frame is
    1.25 ms: well below the vessel's fastest time constant (about 20 ms, the closed loop at the
    paper's gains). A frame is one midpoint (RK2) step with ``b`` held at its mid-frame value:
    the local error is ``O(h^3)``, about 1e-5 of the fastest mode's change per frame, against
    four disturbance and five model evaluations for RK4 with ``b(t)`` at each stage (194 us a
    frame before, most of the budget at 20x real time). The accelerometer reads the mid-frame
    acceleration, the mean over the frame (what an IMU's delta velocity measures). The thrust
    of a PWM pattern is cached: ArduPilot's outputs change at the control rate, not each frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from plant_sim.actuators import ActuatorPlant
from plant_sim.ardupilot.json_backend import FrameTracker, PhysicsState, ServoPacket
from plant_sim.disturbance import Disturbance
from protocol.types import State, Vec3, wrap_angle
from service.core.model import VesselParameters, body_acceleration
from service.core.passthrough import channel_count, commands_for_pwm
from service.core.thrusters import ThrusterFrame, force_from_pwm
from service.record.timeseries import row

GRAVITY = 9.80665  # [m/s^2] standard gravity, as ArduPilot's GRAVITY_MSS
RowSink = Callable[[Sequence[float]], None]


@dataclass
class PhysicsCounters:
    """What the physics has done (for the log and the report at exit)."""

    frames: int = 0  # servo packets that stepped the physics
    resends: int = 0  # servo packets answered without stepping
    rate_changes: int = 0  # frame_rate differing from the one before


class DelayedDisturbance:
    """``b(t) = 0`` before ``start`` [s], the scenario's ``b(t - start)`` after.

    The EKF needs a still boat to initialise; the scenario's disturbance begins when the run
    does: ``start`` may be set later (`start_now`, from a signal of the supervisor that sees
    the service start its reference). Not at the first thrust: ArduPilot's motor outputs blip
    for a moment at boot (measured: at 6.2 s of a paper run), long before arming.
    """

    def __init__(self, disturbance: Disturbance, start: float) -> None:
        self.disturbance = disturbance
        self.start = start  # [s] physics time

    def __call__(self, t: float) -> Vec3:
        if t < self.start:
            return (0.0, 0.0, 0.0)
        b0, b1, b2 = self.disturbance(t - self.start)
        return (float(b0), float(b1), float(b2))


class OmniBoatPhysics:
    """The vessel in ArduPilot's loop: servo packets in, :class:`PhysicsState` out.

    Parameters
    ----------
    truth : VesselParameters
        The vessel integrated.
    frame : ThrusterFrame or None
        Its thrusters; ``frame.servo_channels`` says which packet outputs drive them (None:
        ``actuators`` drive it).
    disturbance : Disturbance
        ``b(t)`` [N, N, N m] in the body frame, ``t`` the physics time.
    x0 : sequence of 6 floats
        Initial ``(x, y, psi, u, v, r)``.
    substeps : int
        Midpoint steps per physics frame (module notes).
    row_sink : callable, optional
        Receives a ``timeseries.csv`` row (``service.record.timeseries.COLUMNS``) every
        ``log_period`` of physics time: the truth, the applied ``tau`` and the true ``b``; the
        reference and the estimate are NaN (the physics knows neither).
    log_period : float
        [s] between rows.
    actuators : ActuatorPlant, optional
        RC passthrough: servo outputs 1..n drive these actuators (`service.core.passthrough`)
        instead of the frame's thrusters.
    """

    def __init__(
        self,
        truth: VesselParameters,
        frame: ThrusterFrame | None,
        disturbance: Disturbance,
        x0: Sequence[float],
        *,
        substeps: int = 1,
        row_sink: RowSink | None = None,
        log_period: float = 0.01,
        actuators: ActuatorPlant | None = None,
    ) -> None:
        if len(x0) != 6:
            raise ValueError(f"x0 needs 6 components (x, y, psi, u, v, r), got {len(x0)}")
        self.truth = truth
        self.frame = frame
        self.actuators = actuators
        if actuators is not None:
            self._outputs = tuple(range(1, channel_count(actuators.actuators) + 1))
        elif frame is not None:
            self._outputs = frame.servo_channels
        else:
            raise ValueError("the physics needs a thruster frame or passthrough actuators")
        self.disturbance = disturbance
        self.x: State = tuple(float(v) for v in x0)  # type: ignore[assignment]
        self.t = 0.0  # [s] physics time
        self.tau: Vec3 = (0.0, 0.0, 0.0)  # [N, N, N m] held since the last frame
        self.substeps = substeps
        self.row_sink = row_sink
        self.log_period = log_period
        self._next_row = 0.0  # [s]
        self.tracker = FrameTracker()
        self._frame_rate: int | None = None
        self.counters = PhysicsCounters()
        self.thrust_started: float | None = None  # [s] physics time of the first thrust
        self.pwm_changed_at: float | None = None  # [s] start of the frame of the latest change
        self._pwm: tuple[int, ...] | None = None  # the latest motor PWM and its force
        self._pwm_force: Vec3 = (0.0, 0.0, 0.0)
        # Mid-frame (u, v, r) and nu_dot of the latest step, for the accelerometer; None
        # before the first step (then evaluated at the state).
        self._mid: tuple[float, float, float, float, float, float] | None = None

    def motor_pwm(self, packet: ServoPacket) -> tuple[int, ...]:
        """The PWM [us] of each thruster, in motor order (or of each passthrough channel),
        from a servo packet."""
        return tuple(packet.pwm[ch - 1] for ch in self._outputs)

    def on_packet(self, packet: ServoPacket) -> PhysicsState:
        """Answer a servo packet: step by ``1 / frame_rate`` unless it repeats the last
        ``frame_count`` (ArduPilot's re-send), then report the state."""
        if not self.tracker.is_new(packet):
            self.counters.resends += 1
            return self.report()
        if self._frame_rate is not None and packet.frame_rate != self._frame_rate:
            self.counters.rate_changes += 1
        self._frame_rate = packet.frame_rate
        pwm = self.motor_pwm(packet)
        dt = 1.0 / packet.frame_rate
        acts = self.actuators
        if pwm != self._pwm:
            self._pwm = pwm
            self.pwm_changed_at = self.t
            if acts is None:
                assert self.frame is not None  # (__init__)
                self._pwm_force = force_from_pwm(self.frame, pwm)
            else:
                acts.command(commands_for_pwm(acts.actuators, pwm))
        tau = self._pwm_force if acts is None else acts.step(self.t, dt, self.x[3])
        if self.thrust_started is None and any(tau):
            self.thrust_started = self.t
        self.step(tau, dt)
        self.counters.frames += 1
        return self.report()

    def step(self, tau: Vec3, dt: float) -> None:
        """Hold ``tau`` [N, N, N m] for ``dt`` [s]."""
        self._record()
        self.tau = tau
        b0, b1, b2 = self.disturbance(self.t + 0.5 * dt)  # held over the frame (module notes)
        f0, f1, f2 = tau[0] + b0, tau[1] + b1, tau[2] + b2
        p, cos, sin = self.truth, math.cos, math.sin
        x, y, psi, u, v, r = self.x
        h = dt / self.substeps
        h2 = 0.5 * h
        for _ in range(self.substeps):
            a0, a1, a2 = body_acceleration(p, u, v, r, f0, f1, f2)
            um, vm, rm = u + h2 * a0, v + h2 * a1, r + h2 * a2
            psim = psi + h2 * r
            c, s = cos(psim), sin(psim)
            a0, a1, a2 = body_acceleration(p, um, vm, rm, f0, f1, f2)
            x += h * (c * um - s * vm)
            y += h * (s * um + c * vm)
            psi += h * rm
            u, v, r = u + h * a0, v + h * a1, r + h * a2
        self._mid = (um, vm, rm, a0, a1, a2)
        self.x = (x, y, psi, u, v, r)
        self.t += dt

    def _record(self) -> None:
        if self.row_sink is None or self.t < self._next_row - 1e-9:
            return
        self._next_row += self.log_period
        b = self.disturbance(self.t)
        self.row_sink(row(t=self.t, state=self.x, tau=self.tau, b=b))

    def body_acceleration(self) -> Vec3:
        """``nu_dot`` [m/s^2, m/s^2, rad/s^2] now, under the held ``tau`` and ``b(t)``."""
        _, _, _, u, v, r = self.x
        b0, b1, b2 = self.disturbance(self.t)
        t0, t1, t2 = self.tau
        a = body_acceleration(self.truth, u, v, r, t0 + b0, t1 + b1, t2 + b2)
        return (float(a[0]), float(a[1]), float(a[2]))

    def specific_force(self) -> Vec3:
        """What the accelerometer measures, body FRD [m/s^2]: acceleration minus gravity (over
        the latest frame, at its midpoint; at the state before the first frame)."""
        if self._mid is None:
            _, _, _, u, v, r = self.x
            u_dot, v_dot, _ = self.body_acceleration()
        else:
            u, v, r, u_dot, v_dot, _ = self._mid
        return (u_dot - r * v, v_dot + r * u, -GRAVITY)

    def report(self) -> PhysicsState:
        """The state as the JSON backend wants it (see the module docstring)."""
        x, y, psi, u, v, r = self.x
        c, s = math.cos(psi), math.sin(psi)
        return PhysicsState(
            timestamp=self.t,
            gyro=(0.0, 0.0, r),
            accel_body=self.specific_force(),
            position=(x, y, 0.0),
            velocity=(c * u - s * v, s * u + c * v, 0.0),
            attitude=(0.0, 0.0, float(wrap_angle(psi))),
        )
