"""A vessel's actuators: what each makes of its command, within its limits and rates.

Four kinds, each at ``(x, y)`` [m] in the body frame (FRD: x forward, y starboard), pushing
along a direction ``a`` [rad] from body x toward body y:

* ``propeller``: fixed along ``angle``;
* ``propeller_rudder``: a propeller along body x with a rudder in its slipstream. The rudder at
  ``delta`` [rad] gives a lift across, ``L = lift_slope * T * delta`` for ``T >= 0`` and none
  astern (no slipstream over the rudder); positive ``delta`` pushes the stern to starboard;
* ``tunnel``: fixed along ``angle`` (a bow tunnel thruster points at +-90 deg), its thrust lost
  with forward speed: ``T_eff = T / (1 + (u / speed_half)^2)``;
* ``azimuth``: a propeller that turns, ``a`` within ``angle_rate``, never inside a forbidden
  sector (where its wash would hit the hull or another thruster).

Thrust ``T`` [N] is within ``[-max_astern, max_forward]`` and changes at most ``thrust_rate``
[N/s] (the spin-up of the propeller); angles (rudder, azimuth) at most ``angle_rate`` [rad/s].
A command's thrust maps to a normalised propeller speed ``n`` in [-1, 1] by the quadratic law
``T = max_forward n^2`` ahead and ``-max_astern n^2`` astern (`speed_for_thrust`): what a
motor controller is sent. A thruster whose controller is calibrated to thrust (``linear``, as
ArduPilot's MOT_THST_EXPO 0 assumes) has ``T = max_forward n`` and ``max_astern n``.

The force and moment on the hull: ``X = sum F_x``, ``Y = sum F_y``, ``N = sum (x F_y - y
F_x)`` (positive N turns the bow to starboard).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from protocol.types import Vec3, wrap_angle
from service.core.errors import ParameterError

__all__ = [
    "Actuator",
    "ActuatorCommand",
    "ActuatorKind",
    "ActuatorSet",
    "in_sector",
    "speed_for_thrust",
    "thrust_for_speed",
]


class ActuatorKind(enum.Enum):
    """What an actuator is (module notes)."""

    PROPELLER = "propeller"
    PROPELLER_RUDDER = "propeller_rudder"
    TUNNEL = "tunnel"
    AZIMUTH = "azimuth"


@dataclass(frozen=True)
class Actuator:
    """One actuator (module notes); angles in radians, forces in newtons."""

    name: str
    kind: ActuatorKind
    x: float  # [m] body x of where it pushes
    y: float  # [m] body y
    max_forward: float  # [N] thrust ahead, > 0
    max_astern: float  # [N] thrust astern (a positive number; 0: none)
    thrust_rate: float = math.inf  # [N/s] largest change of thrust
    linear: bool = False  # thrust proportional to the command (else to its square)
    angle: float = 0.0  # [rad] direction of thrust (propeller, tunnel); an azimuth's at rest
    angle_limit: float = math.pi  # [rad] |delta| of a rudder; an azimuth turns fully
    angle_rate: float = math.inf  # [rad/s] rudder or azimuth
    forbidden: tuple[tuple[float, float], ...] = ()  # [rad] azimuth: sectors (from, to), ccw
    lift_slope: float = 0.0  # [1/rad] rudder: lift per newton of thrust per radian
    speed_half: float = math.inf  # [m/s] tunnel: the forward speed that halves its thrust

    def __post_init__(self) -> None:
        def bad(field: str, message: str) -> ParameterError:
            return ParameterError(f"{self.name}.{field}", message)

        if not (math.isfinite(self.max_forward) and self.max_forward > 0.0):
            raise bad("max_forward", f"must be a thrust > 0 N, got {self.max_forward!r}")
        if not (math.isfinite(self.max_astern) and self.max_astern >= 0.0):
            raise bad("max_astern", f"must be a thrust >= 0 N, got {self.max_astern!r}")
        for field, value in (("thrust_rate", self.thrust_rate), ("angle_rate", self.angle_rate),
                             ("speed_half", self.speed_half)):  # fmt: skip
            if not value > 0.0:
                raise bad(field, f"must be > 0, got {value!r}")
        if self.kind is ActuatorKind.PROPELLER_RUDDER:
            if not 0.0 < self.angle_limit <= math.pi / 2:
                raise bad("angle_limit", "a rudder's must be in (0, 90] deg")
            if not self.lift_slope > 0.0:
                raise bad("lift_slope", f"a rudder's must be > 0, got {self.lift_slope!r}")
        if self.kind is ActuatorKind.AZIMUTH and self.in_forbidden(self.angle):
            raise bad("angle", "its angle at rest is inside a forbidden sector")

    def in_forbidden(self, a: float) -> bool:
        """Whether direction ``a`` [rad] is inside one of the forbidden sectors."""
        return any(in_sector(a, lo, hi) for lo, hi in self.forbidden)

    def force(self, thrust: float, angle: float, surge_speed: float = 0.0) -> tuple[float, float]:
        """``(F_x, F_y)`` [N] of ``thrust`` [N] at ``angle`` [rad] (a rudder's ``delta``;
        ignored for fixed ones) at forward speed ``surge_speed`` [m/s]."""
        kind = self.kind
        if kind is ActuatorKind.PROPELLER_RUDDER:
            lift = self.lift_slope * max(thrust, 0.0) * angle
            return thrust, lift
        if kind is ActuatorKind.AZIMUTH:
            return thrust * math.cos(angle), thrust * math.sin(angle)
        if kind is ActuatorKind.TUNNEL:
            thrust = thrust * self.effectiveness(surge_speed)
        return thrust * math.cos(self.angle), thrust * math.sin(self.angle)

    def respond(
        self, state: ActuatorCommand, target: ActuatorCommand, dt: float
    ) -> ActuatorCommand:
        """Where this actuator is ``dt`` [s] after ``state``, moving toward ``target`` within
        its rates: thrust at ``thrust_rate`` (the propeller's spin-up), the angle at
        ``angle_rate`` the short way round (the allocation never asks it through a forbidden
        sector)."""
        step = self.thrust_rate * dt
        thrust = state.thrust + min(max(target.thrust - state.thrust, -step), step)
        if self.kind is ActuatorKind.AZIMUTH:
            turn = wrap_angle(target.angle - state.angle)
        else:
            turn = target.angle - state.angle
        step = self.angle_rate * dt
        return ActuatorCommand(thrust, state.angle + min(max(turn, -step), step))

    def effectiveness(self, surge_speed: float) -> float:
        """The share of its thrust a tunnel thruster gives at ``surge_speed`` [m/s] (1 for
        every other kind)."""
        if self.kind is not ActuatorKind.TUNNEL or math.isinf(self.speed_half):
            return 1.0
        return 1.0 / (1.0 + (surge_speed / self.speed_half) ** 2)


def in_sector(a: float, lo: float, hi: float) -> bool:
    """Whether ``a`` lies strictly inside the sector from ``lo`` to ``hi`` [rad], going the
    way angles increase (from body x toward body y)."""
    width = (hi - lo) % (2.0 * math.pi)
    return 0.0 < (a - lo) % (2.0 * math.pi) < width


class ActuatorCommand(NamedTuple):
    """One actuator's command: the angle is a rudder's ``delta``, an azimuth's direction,
    unused (0) for fixed ones."""

    thrust: float  # [N]
    angle: float = 0.0  # [rad]


@dataclass(frozen=True)
class ActuatorSet:
    """A vessel's actuators."""

    name: str
    actuators: tuple[Actuator, ...]

    def __post_init__(self) -> None:
        if not self.actuators:
            raise ParameterError("actuators", "the set is empty")
        names = [a.name for a in self.actuators]
        for name in names:
            if names.count(name) > 1:
                raise ParameterError("actuators", f"two actuators are named {name!r}")

    def force(self, commands: Sequence[tuple[float, float]], surge_speed: float = 0.0) -> Vec3:
        """``(X, Y, N)`` [N, N, N m] on the hull for one command per actuator."""
        if len(commands) != len(self.actuators):
            raise ValueError(
                f"commands: expected {len(self.actuators)} (one per actuator), got {len(commands)}"
            )
        X = Y = N = 0.0
        for act, (thrust, angle) in zip(self.actuators, commands, strict=True):
            fx, fy = act.force(thrust, angle, surge_speed)
            X += fx
            Y += fy
            N += act.x * fy - act.y * fx
        return (X, Y, N)

    def at_rest(self) -> tuple[ActuatorCommand, ...]:
        """No thrust, every angle at rest (rudders amidships)."""
        return tuple(
            ActuatorCommand(0.0, a.angle if a.kind is ActuatorKind.AZIMUTH else 0.0)
            for a in self.actuators
        )


def speed_for_thrust(act: Actuator, thrust: float) -> float:
    """The normalised propeller speed in [-1, 1] for ``thrust`` [N] (module notes)."""
    law = (lambda f: f) if act.linear else math.sqrt
    if thrust >= 0.0:
        return law(min(thrust / act.max_forward, 1.0))
    if act.max_astern == 0.0:
        return 0.0
    return -law(min(-thrust / act.max_astern, 1.0))


def thrust_for_speed(act: Actuator, n: float) -> float:
    """The thrust [N] of normalised propeller speed ``n`` in [-1, 1] (module notes)."""
    n = min(max(n, -1.0), 1.0)
    m = abs(n) if act.linear else n * n
    return act.max_forward * m if n >= 0.0 else -act.max_astern * m
