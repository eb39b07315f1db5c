"""Actuator commands as RC PWM for ArduPilot's RC passthrough: one channel per propeller speed,
one more per rudder or azimuth angle, from RC9 on.

With ``SERVOn_FUNCTION`` 59-66 (RCIN9-RCIN16) ArduPilot copies RC input 9-16 to servo output
``n`` as it is, in every mode, armed or not (no trim, no limits, no mixer;
``SRV_Channel::output_ch``): the service's allocation drives each actuator through
RC_CHANNELS_OVERRIDE, and the ArduPilot physics reads the servo outputs back into actuator
commands through the same map. Why 9-16: ArduPilot's channels 1-4 steer and throttle and 5-8
default to mode and auxiliary switches, and SITL's own RC input holds 5-8 at 1000-1800 us
once an override times out; 9-16 have no role and fall back to 0 us, which reads as "no
signal": no thrust (a stopped service stops the thrusters within RC_OVERRIDE_TIME).

The map, for actuators in the actuator file's order (channel ``k`` of the list is RC ``9 + k``
and servo output ``1 + k``):

* a propeller speed ``n`` in [-1, 1] (`service.core.actuators.speed_for_thrust`) is
  ``1500 + 400 n`` [us], 1100-1900 us (ArduPilot's default SERVOn_MIN/MAX, a common ESC
  calibration);
* a rudder's ``delta`` is ``1500 + 400 delta / angle_limit``; an azimuth's direction ``a`` in
  (-pi, pi] is ``1500 + 400 a / pi``;
* a PWM outside 1100-1900 us is no command (None): the actuator spins down and keeps its
  angle. That covers 0 us (no RC signal) and ArduPilot's own outputs at boot, before the
  service: 1000 us on output 1 for the first seconds (measured with the shared SITL binary),
  which would otherwise be full astern.

Resolution (1 us): speed 0.0025, so thrust ``5e-3 n T_max`` near full (quadratic law) and
``6e-6 T_max`` at the first step; a 35 deg rudder 0.09 deg; an azimuth 0.45 deg. The service
sends the commands rounded to it and tells the observer the force of the rounded commands.
"""

from __future__ import annotations

import math

from protocol.types import wrap_angle
from service.core.actuators import (
    ActuatorCommand,
    ActuatorKind,
    ActuatorSet,
    speed_for_thrust,
    thrust_for_speed,
)
from service.core.errors import ParameterError

__all__ = [
    "FIRST_RC_CHANNEL",
    "PWM_TRIM",
    "channel_count",
    "commands_for_pwm",
    "pwm_for_commands",
]

FIRST_RC_CHANNEL = 9  # RC9: RCIN9 is SERVOn_FUNCTION 59
MAX_CHANNELS = 8  # RC9-RC16
PWM_TRIM = 1500  # [us] zero speed, angle amidships
PWM_SPAN = 400  # [us] from trim to full
PWM_VALID = (PWM_TRIM - PWM_SPAN, PWM_TRIM + PWM_SPAN)  # [us] outside: no signal


def _angled(kind: ActuatorKind) -> bool:
    return kind in (ActuatorKind.PROPELLER_RUDDER, ActuatorKind.AZIMUTH)


def channel_count(actuators: ActuatorSet) -> int:
    """The channels ``actuators`` take (module notes).

    Raises
    ------
    ParameterError
        More than RC9-RC16 hold.
    """
    n = sum(1 + _angled(a.kind) for a in actuators.actuators)
    if n > MAX_CHANNELS:
        raise ParameterError(
            "actuators",
            f"{actuators.name!r} needs {n} RC channels; passthrough has RC9-RC16 ({MAX_CHANNELS})",
        )
    return n


def _angle_scale(kind: ActuatorKind, angle_limit: float) -> float:
    return angle_limit if kind is ActuatorKind.PROPELLER_RUDDER else math.pi


def _pwm(value: float) -> int:
    return PWM_TRIM + round(PWM_SPAN * min(max(value, -1.0), 1.0))


def pwm_for_commands(
    actuators: ActuatorSet, commands: tuple[ActuatorCommand, ...]
) -> tuple[int, ...]:
    """The PWM [us] of each channel for one command per actuator."""
    out: list[int] = []
    for act, c in zip(actuators.actuators, commands, strict=True):
        out.append(_pwm(speed_for_thrust(act, c.thrust)))
        if _angled(act.kind):
            angle = c.angle if act.kind is ActuatorKind.PROPELLER_RUDDER else wrap_angle(c.angle)
            out.append(_pwm(angle / _angle_scale(act.kind, act.angle_limit)))
    return tuple(out)


def commands_for_pwm(
    actuators: ActuatorSet, pwm: tuple[int, ...]
) -> tuple[ActuatorCommand | None, ...]:
    """The command of each actuator from its channels' PWM [us] (module notes; None: no
    signal)."""
    out: list[ActuatorCommand | None] = []
    k = 0
    for act in actuators.actuators:
        values = pwm[k : k + 1 + _angled(act.kind)]
        k += len(values)
        if not all(PWM_VALID[0] <= v <= PWM_VALID[1] for v in values):
            out.append(None)
            continue
        n = (values[0] - PWM_TRIM) / PWM_SPAN
        angle = 0.0
        if len(values) == 2:
            angle = (values[1] - PWM_TRIM) / PWM_SPAN * _angle_scale(act.kind, act.angle_limit)
        out.append(ActuatorCommand(thrust_for_speed(act, n), angle))
    return tuple(out)
