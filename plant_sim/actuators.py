"""The vessel's actuators as the hull feels them: commands followed within their rates, faults.

The service's allocation (`service.core.allocation`) sends each actuator a command; what acts on
the hull is what the actuators make while they follow it (`Actuator.respond`: the propeller's
spin-up at ``thrust_rate``, the rudder's or azimuth's turn at ``angle_rate``) through their
thrust maps and speed effects (`ActuatorSet.force`), less any that has failed. One
`ActuatorPlant` serves the in-process run and the SITL vehicle: over each physics step the
hull gets the force of the actuators at the step's middle, held (the RK4 step's zero-order
hold), and the actuators move on to the step's end.

A failed actuator (``simulation.actuator_faults``: a drive that trips, a fouled propeller)
makes no thrust from ``start`` to ``end`` and keeps its angle; the guidance is not told: it
learns of the loss from the operator (`service.core.allocation.Allocator.lose`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from protocol.types import Vec3
from service.config import fields as val
from service.config.fields import ConfigError
from service.core.actuators import ActuatorCommand, ActuatorKind, ActuatorSet

__all__ = ["ActuatorFault", "ActuatorPlant", "faults_from_list"]


class ActuatorFault(NamedTuple):
    """One actuator that makes no thrust over ``[start, end)`` [s] of simulated time."""

    actuator: str
    start: float  # [s]
    end: float = math.inf  # [s]


def faults_from_list(
    spec: Any, field: str, actuators: ActuatorSet | None
) -> tuple[ActuatorFault, ...]:
    """``simulation.actuator_faults``: ``[{actuator: NAME, start: s, end: s}]`` (``end``
    optional: never back), each naming an actuator of the guidance's set.

    Raises
    ------
    ConfigError
        One line naming the entry's field.
    """
    if spec is None:
        return ()
    if not isinstance(spec, list):
        raise ConfigError(field, "expected a list of {actuator, start, end}")
    if spec and actuators is None:
        raise ConfigError(field, "needs guidance.actuators (the actuators that can fail)")
    names = {a.name for a in actuators.actuators} if actuators is not None else set()
    out = []
    for i, item in enumerate(spec):
        where = f"{field}[{i}]"
        entry: Mapping[str, Any] = val.mapping(item, where)
        val.check_keys(entry, where, ("actuator", "start"), ("end",))
        name = val.text(entry["actuator"], f"{where}.actuator")
        if name not in names:
            raise ConfigError(f"{where}.actuator", f"{name!r} is not one of {sorted(names)}")
        start = val.number(entry["start"], f"{where}.start", nonnegative=True)
        end = math.inf
        if "end" in entry:
            end = val.number(entry["end"], f"{where}.end", positive=True)
        if end <= start:
            raise ConfigError(f"{where}.end", f"must be after start ({start:g} s), got {end:g}")
        out.append(ActuatorFault(name, start, end))
    return tuple(out)


class ActuatorPlant:
    """The actuators' state, the command they follow and their faults (module notes).

    Parameters
    ----------
    actuators : ActuatorSet
    faults : sequence of ActuatorFault, optional
    """

    def __init__(self, actuators: ActuatorSet, faults: Sequence[ActuatorFault] = ()) -> None:
        self.actuators = actuators
        self.faults = tuple(faults)
        self.state: tuple[ActuatorCommand, ...] = actuators.at_rest()
        self.target: tuple[ActuatorCommand, ...] = self.state
        # The force of settled actuators, kept while neither they, the faults nor (with a
        # tunnel thruster) the speed change: ArduPilot's physics steps at 1200 Hz, its
        # commands change at 100.
        self._speed_matters = any(a.kind is ActuatorKind.TUNNEL for a in actuators.actuators)
        self._settled_key: tuple[object, ...] | None = None
        self._settled: Vec3 = (0.0, 0.0, 0.0)

    def command(self, target: Sequence[ActuatorCommand | None]) -> None:
        """Follow ``target`` (one command per actuator; None: spin down, keep the angle) from
        now on."""
        if len(target) != len(self.state):
            raise ValueError(f"commands: expected {len(self.state)}, got {len(target)}")
        self.target = tuple(
            ActuatorCommand(0.0, s.angle) if c is None else c
            for c, s in zip(target, self.state, strict=True)
        )

    def stop(self) -> None:
        """Spin down (no thrust), every angle where it is: a failsafe, a timeout, disarmed."""
        self.command([None] * len(self.state))

    def failed(self, t: float) -> frozenset[str]:
        """The actuators failed at simulated time ``t`` [s]."""
        return frozenset(f.actuator for f in self.faults if f.start <= t < f.end)

    def step(self, t: float, h: float, surge_speed: float) -> Vec3:
        """The force [N, N, N m] to hold over ``[t, t + h]`` at forward speed ``surge_speed``
        [m/s] (the actuators at the step's middle); the actuators move on to ``t + h``."""
        failed = self.failed(t) if self.faults else frozenset()
        if self.state == self.target:  # settled (most steps): the force of what they hold
            key = (self.target, failed, surge_speed if self._speed_matters else 0.0)
            if key != self._settled_key:
                self._settled_key = key
                self._settled = self._force(self.target, failed, surge_speed)
            return self._settled
        acts = self.actuators.actuators
        middle = [
            a.respond(s, c, 0.5 * h) for a, s, c in zip(acts, self.state, self.target, strict=True)
        ]
        self.state = tuple(
            a.respond(s, c, h) for a, s, c in zip(acts, self.state, self.target, strict=True)
        )
        return self._force(middle, failed, surge_speed)

    def _force(
        self, state: Sequence[ActuatorCommand], failed: frozenset[str], surge_speed: float
    ) -> Vec3:
        """What actuators at ``state`` make, the ``failed`` ones nothing."""
        if failed:
            state = [
                ActuatorCommand(0.0, s.angle) if a.name in failed else s
                for a, s in zip(self.actuators.actuators, state, strict=True)
            ]
        return self.actuators.force(state, surge_speed)
