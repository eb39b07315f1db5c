"""What the vehicle can apply of the force the law asks for: the applied force, decided before
the observer sees it.

The paper's observer (eq. 8) integrates the force that acts on the hull. Wherever the vehicle
cannot make the force asked for (a thruster frame that scales the three axes down together,
PWM rounding, later thrusters with their own limits), the observer must be told what the vehicle
will apply, not what was asked, or it reads the difference as a disturbance. An `Actuation` is
that model of the vehicle: the node calls it after the law and its saturation, and the applied
force goes to the observer, the force history the prediction uses, the record and the wire. The
vehicle's codec then only encodes ``Applied.command`` (or the force itself).

A profile picks its actuation (`service.vehicles`): ours takes the force as it is
(`ForceActuation`), or, with ``guidance.actuators``, the force the allocation's commands make
(`AllocatedActuation`); ArduPilot Rover on an omni frame gets RC inputs through its mixer
(`OmniFrameActuation`), or with ``guidance.actuators`` each actuator's PWM through RC
passthrough (`PassthroughActuation`).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

from protocol.types import ActuatorSetpoint, Vec3, wrap_angle
from service.core.actuators import ActuatorCommand, ActuatorSet, speed_for_thrust
from service.core.allocation import Allocated, Allocator
from service.core.passthrough import commands_for_pwm, pwm_for_commands
from service.core.thrusters import RcOverride, ThrusterFrame, rc_override_for_force

__all__ = [
    "Actuation",
    "AllocatedActuation",
    "AllocatedCommands",
    "Applied",
    "ForceActuation",
    "OmniFrameActuation",
    "PassthroughActuation",
]


class AllocatedCommands(NamedTuple):
    """One tick's commands of the allocation, for the vehicle (GUIDANCE_ACTUATOR_SETPOINT)."""

    actuators: ActuatorSet
    commands: tuple[ActuatorCommand, ...]

    def setpoint(self, time_s: float, seq: int) -> ActuatorSetpoint:
        """The wire's form: each thrust as its propeller speed, angles in (-pi, pi]."""
        acts = self.actuators.actuators
        return ActuatorSetpoint(
            time_s=time_s,
            seq=seq,
            speeds=tuple(
                speed_for_thrust(a, c.thrust) for a, c in zip(acts, self.commands, strict=True)
            ),
            angles=tuple(wrap_angle(c.angle) for c in self.commands),
        )


class Applied(NamedTuple):
    """The force the vehicle will apply for a force asked of it."""

    force: Vec3  # [N, N, N m] what acts on the hull, as far as the model knows
    scaled: bool  # the force asked for was beyond the vehicle: it applies less
    command: RcOverride | AllocatedCommands | None  # the profile's own (None: the force)


class Actuation(Protocol):
    """A vehicle's model of what it applies (module notes)."""

    def apply(self, tau: Vec3, surge_speed: float = 0.0) -> Applied:
        """What the vehicle applies when asked for ``tau`` [N, N, N m] at forward speed
        ``surge_speed`` [m/s]."""
        ...


class ForceActuation:
    """A vehicle that applies the force it is sent (our SITL vehicle, GUIDANCE_FORCE_SETPOINT)."""

    def apply(self, tau: Vec3, surge_speed: float = 0.0) -> Applied:
        return Applied(tau, False, None)


class AllocatedActuation:
    """A vehicle whose actuators the service allocates to (`service.core.allocation`): what
    it applies is what the commands make, within the actuators' limits and rates. Its
    vehicle is sent the commands (and that force, for its log and for a vehicle that
    allocates for itself)."""

    def __init__(self, allocator: Allocator) -> None:
        self.allocator = allocator
        self.last: Allocated | None = None

    def apply(self, tau: Vec3, surge_speed: float = 0.0) -> Applied:
        self.last = out = self.allocator.allocate(tau, surge_speed)
        acts = self.allocator.actuators
        sent = self.as_sent(out.commands)
        # What the commands make: the allocation's own figure unless the wire changed them
        achieved = out.achieved if sent is out.commands else acts.force(sent, surge_speed)
        scaled = any(s != 0.0 for s in out.shortfall)
        return Applied(achieved, scaled, AllocatedCommands(acts, sent))

    def as_sent(self, commands: tuple[ActuatorCommand, ...]) -> tuple[ActuatorCommand, ...]:
        """The commands as the vehicle gets them (ours: as they are)."""
        return commands


class OmniFrameActuation:
    """ArduPilot Rover on an omni frame: the force through RC inputs, the mixer and the
    thrusters (`service.core.thrusters.rc_override_for_force`), what the boat will get to the
    resolution of its PWM."""

    def __init__(self, frame: ThrusterFrame) -> None:
        self.frame = frame

    def apply(self, tau: Vec3, surge_speed: float = 0.0) -> Applied:
        rc = rc_override_for_force(self.frame, tau)
        return Applied(rc.force, rc.saturated, rc)


class PassthroughActuation(AllocatedActuation):
    """ArduPilot Rover with RC passthrough (`service.core.passthrough`): the allocation's
    commands as whole-microsecond PWM, one channel each; what it applies is what the rounded
    commands make."""

    def as_sent(self, commands: tuple[ActuatorCommand, ...]) -> tuple[ActuatorCommand, ...]:
        """The commands rounded to the PWM's microsecond, as ArduPilot passes them on."""
        acts = self.allocator.actuators
        sent = commands_for_pwm(acts, pwm_for_commands(acts, commands))
        return tuple(c if c is not None else ActuatorCommand(0.0) for c in sent)
